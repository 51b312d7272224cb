"""MonoSLAM on real images: the camera-only EuRoC MH_01 recording (``../shared/data/
euroc_mh01_cam0``, 320 hand-held frames) — the loader and data model, the ground truth's frame
checked against the images themselves (OpenCV's essential matrix), and the filter on a short
slice at half resolution against that truth. The full 16 s runs and the peers are in
``benchmarks/bench_monoslam.py``."""


import numpy as np
import pytest

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io import euroc
from fgfusion.types import Sequence

cv2 = pytest.importorskip("cv2")

DATA = data_path()
ROOT = DATA / "euroc_mh01_cam0"
GT = ROOT / "mav0" / "state_groundtruth_estimate0" / "MH01_GT_orbslam3_eval.txt"

pytestmark = pytest.mark.needs_data(ROOT)


@pytest.fixture(scope="module")
def full():
    return datasets.load(f"euroc:{ROOT}")[0]


@pytest.fixture(scope="module")
def half():
    return datasets.load(f"euroc:{ROOT}:camera_scale=0.5")[0]


def _camera_truth(seq):
    q_nb, _, inside = metrics.resample(seq.truth, seq.camera.t)
    assert inside.all()
    return rot.mul(q_nb, seq.camera.q_imu_cam_wxyz)


def test_camera_only_recording_loads(full):
    seq = full
    assert seq.imu is None and seq.meta["camera_only"] is True
    cam = seq.camera
    assert len(cam) == 320 and (cam.width, cam.height) == (752, 480)
    assert cam.frame(0).shape == (480, 752) and cam.frame(0).dtype == np.uint8
    assert np.median(np.diff(cam.t)) == pytest.approx(0.05, abs=1e-6)
    assert seq.duration_s == pytest.approx(319 * 0.05, abs=1e-3)
    # stamps parsed exactly (19-digit ns): the truth has a sample at every image
    first_ns = int(GT.read_text().split()[0].split(".")[0])
    assert seq.truth.t[0] == pytest.approx(first_ns // 10**9 + (first_ns % 10**9) * 1e-9, abs=1e-7)
    k = np.searchsorted(seq.truth.t, cam.t)
    assert np.abs(seq.truth.t[k] - cam.t).max() < 1e-6
    assert seq.meta["groundtruth_format"] == "orbslam3_cam0"


def test_half_resolution_scales_the_intrinsics(half, full):
    full = full.camera
    cam = half.camera
    assert (cam.width, cam.height) == (376, 240) and cam.frame(5).shape == (240, 376)
    np.testing.assert_allclose(cam.K[0, 0], full.K[0, 0] / 2)
    np.testing.assert_allclose(cam.K[:2, 2], (full.K[:2, 2] + 0.5) / 2 - 0.5)
    # the same world point lands on the same place of the scene in both images
    ray = np.array([[0.2, -0.1, 1.0]])
    uv_full, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), full.K, full.dist)
    uv_half, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose((uv_half.ravel() + 0.5) * 2 - 0.5, uv_full.ravel(), atol=1e-9)


def _essential_rotation(cam, i, j):
    """OpenCV's two-view rotation (camera i <- camera j) from KLT tracks: an oracle independent of
    the truth file's conventions."""
    a, b = cam.frame(i), cam.frame(j)
    p = cv2.goodFeaturesToTrack(a, 300, 0.01, 10)
    n, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, winSize=(21, 21), maxLevel=3)
    ok = st.ravel() == 1
    xa, xb = cv2.undistortPoints(p[ok], cam.K, cam.dist), cv2.undistortPoints(n[ok], cam.K, cam.dist)
    E, _ = cv2.findEssentialMat(xa, xb, np.eye(3), cv2.RANSAC, 0.999, 1e-3)
    _, R, _, _ = cv2.recoverPose(E, xa, xb)
    return rot.from_matrix(R.T)  # recoverPose: x_j = R x_i


def test_truth_frame_agrees_with_the_images(full):
    """The truth file is ORB-SLAM3's left-camera truth (q_world_cam = conj of its w-first
    quaternion). Read as its ORIGIN.md says (x-first body quaternion), the images rotate about
    other axes."""
    q_wc = _camera_truth(full)
    raw = np.loadtxt(GT)
    k = np.searchsorted(raw[:, 0], full.camera.t * 1e9 - 1e3)
    q_origin = rot.mul(rot.normalize(raw[k][:, [7, 4, 5, 6]]), full.camera.q_imu_cam_wxyz)
    for i, j in ((20, 24), (0, 10)):
        r_img = _essential_rotation(full.camera, i, j)
        r_truth = rot.mul(rot.conj(q_wc[i]), q_wc[j])
        r_origin = rot.mul(rot.conj(q_origin[i]), q_origin[j])
        moved = np.degrees(rot.angle_between(r_truth, np.array([1.0, 0, 0, 0])))
        assert moved > 2.0
        assert np.degrees(rot.angle_between(r_img, r_truth)) < 0.3
        assert np.degrees(rot.angle_between(r_img, r_origin)) > 0.5 * moved


def test_orbslam3_truth_reader_round_trip(tmp_path):
    """The reader's convention against a file written here from known poses."""
    rng = np.random.default_rng(3)
    q_wc = rot.normalize(rng.normal(size=(5, 4)))
    p = rng.normal(size=(5, 3))
    ns = 1403636580863555584 + 50_000_000 * np.arange(5)
    qf = rot.conj(q_wc)
    lines = [f"{n}.0000000000 " + " ".join(f"{v:.12f}" for v in np.r_[p[i], qf[i]]) for i, n in enumerate(ns)]
    f = tmp_path / "gt.txt"
    f.write_text("\n".join(lines) + "\n")
    t, pr, qr = euroc.read_orbslam3_camera_truth(f)
    assert t[1] - t[0] == pytest.approx(0.05, abs=1e-6) and t[0] == pytest.approx(1403636580.863555584, abs=1e-6)
    np.testing.assert_allclose(pr, p, atol=1e-9)
    assert np.degrees(rot.angle_between(qr, q_wc)).max() < 1e-6
    f.write_text(lines[0] + "\n" + lines[1][:40] + "\n")
    with pytest.raises(ValueError, match=r"gt.txt:2: expected 8 columns"):
        euroc.read_orbslam3_camera_truth(f)


def test_imu_methods_refuse_a_camera_only_sequence(half):
    with pytest.raises(ValueError, match="ahrs-ekf needs an IMU; euroc_mh01_cam0 is a camera-only"):
        estimators.run("ahrs-ekf", half)
    with pytest.raises(ValueError, match="align='ahrs' needs an IMU"):
        estimators.run("monoslam", half, align="ahrs", max_frames=3)
    with pytest.raises(ValueError, match="imu is None and there is no camera"):
        Sequence(imu=None, name="empty")


def test_monoslam_tracks_a_real_slice(half, monkeypatch):
    """3 s of real hand-held motion (17° from the first frame): within about 1° of the truth."""
    import fgfusion.methods.monoslam as mm

    raw = mm.monoslam_track(half, max_frames=60)
    monkeypatch.setattr(mm, "monoslam_track", lambda *a, **k: raw)  # one SLAM run for both alignments
    tr = estimators.run("monoslam", half)
    assert tr.frame == "ENU" and len(tr) == 60 and tr.valid.all()
    q_wc = _camera_truth(half)[:60]
    assert np.degrees(rot.angle_between(q_wc, q_wc[0])).max() > 15.0
    e = np.degrees(metrics.total_error(tr.quat_wxyz, metrics.resample(half.truth, tr.t)[0]))
    assert e[0] < 1e-6  # align=first: exact at the first image
    assert e.max() < 1.5 and metrics.rmse(e) < 0.8
    fit = estimators.run("monoslam", half, align="fit")
    e_fit = np.degrees(metrics.total_error(fit.quat_wxyz, metrics.resample(half.truth, fit.t)[0]))
    assert metrics.rmse(e_fit) <= metrics.rmse(e) + 1e-9  # the best-fit rotation cannot do worse
    assert np.degrees(rot.angle_between(fit.quat_wxyz, tr.quat_wxyz)).std() < 1e-6  # one constant rotation


def _read_entities(path, wanted):
    """entity -> {time ns: {component: python value}} read back with rerun's own reader."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out = {w: {} for w in wanted}
    for ch in RrdReader(str(path)).stream():
        if ch.entity_path not in out or ch.is_static:
            continue
        rb = ch.to_record_batch()
        ts = rb.column("time").cast(pa.int64()).to_pylist()
        for name in rb.schema.names:
            if ":" in name:
                for t, v in zip(ts, rb.column(name).to_pylist(), strict=True):
                    if v is not None:
                        out[ch.entity_path].setdefault(int(t), {})[name] = v
    return out


def test_rerun_feature_level_inspection(half, tmp_path, monkeypatch):
    """--rerun's feature-level entities, read back from the .rrd, against the SLAM's own records
    and geometry: predicted features, 95 % ellipses (χ²₂ = 5.99 on every outline point), the
    matches the EKF used and the RANSAC-rejected ones (two features get a match 12 px off in
    every image: they must be drawn as rejected), the camera pose and the map."""
    from fgfusion.viz.rerun_bridge import log_run
    from kalman_baseline.monoslam import MonoSLAM

    injected = []  # (frame, z) of the wrong matches
    orig = MonoSLAM._match

    def match(self, i, img, tmpl, uv, S):
        z = orig(self, i, img, tmpl, uv, S)
        if self.features[i].uid in (1, 4) and z is not None:
            z = z + np.array([12.0, -5.0])
            injected.append((self.frame_index, z))
        return z

    monkeypatch.setattr(MonoSLAM, "_match", match)
    tr = estimators.run("monoslam", half, max_frames=12)
    assert len(injected) >= 10
    path = tmp_path / "slam.rrd"
    log_run(str(path), half, {"monoslam": tr})
    img = "/slam/monoslam/world/camera/image"
    ents = [img, f"{img}/predicted", f"{img}/ellipses", f"{img}/inliers", f"{img}/rejected",
            "/slam/monoslam/world/camera", "/slam/monoslam/world/map"]
    got = _read_entities(path, ents)
    for e in ents:
        assert len(got[e]) == 12, e  # one row per image
    recs = tr.extras["features"]
    for r in recs[1:]:
        t = int(round(r["t"] * 1e9))
        k = min(got[f"{img}/predicted"], key=lambda x: abs(x - t))
        assert abs(k - t) < 1000
        pred = np.array(got[f"{img}/predicted"][k]["Points2D:positions"])
        np.testing.assert_allclose(pred, r["uv_pred"], atol=1e-3)
        # the ellipse outlines: every point at Mahalanobis distance² 5.991 from its prediction
        strips = got[f"{img}/ellipses"][k]["LineStrips2D:strips"]
        s = r["searched"]
        assert len(strips) == s.sum()
        for pts, uv, S in zip(strips, r["uv_pred"][s], r["S"][s], strict=True):
            d = np.array(pts) - uv
            m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
            np.testing.assert_allclose(m2, 5.991, rtol=1e-3)
        inl = np.array(got[f"{img}/inliers"][k].get("Points2D:positions", [])).reshape(-1, 2)
        rej = np.array(got[f"{img}/rejected"][k].get("Points2D:positions", [])).reshape(-1, 2)
        assert len(inl) == tr.extras["n_inliers"][r["frame"]]
        assert len(inl) + len(rej) == tr.extras["n_matched"][r["frame"]]
        # the camera centre and the map points as the SLAM holds them
        np.testing.assert_allclose(np.ravel(got["/slam/monoslam/world/camera"][k]["Transform3D:translation"]), r["r"],
                                   atol=1e-5)
        mp = np.array(got["/slam/monoslam/world/map"][k]["Points3D:positions"])
        np.testing.assert_allclose(mp, r["map_xyz"], rtol=1e-5, atol=1e-5)
    # every injected outlier is drawn as rejected, at its (wrong) position
    by_frame = {int(r["frame"]): int(round(r["t"] * 1e9)) for r in recs}
    for f, z in injected:
        k = min(got[f"{img}/rejected"], key=lambda x: abs(x - by_frame[f]))
        rej = np.array(got[f"{img}/rejected"][k].get("Points2D:positions", [])).reshape(-1, 2)
        assert len(rej) and np.min(np.linalg.norm(rej - z, axis=1)) < 1e-3, (f, z)
    # the image and its pinhole (the frustum in 3-D) are there
    first = next(iter(got[img].values()))
    assert "EncodedImage:blob" in first
    assert sum(len(v.get("Points2D:positions", [])) for v in got[f"{img}/inliers"].values()) > 100


def test_camera_truth_is_the_files_camera_pose(full):
    """Body truth (the loader's mapping through T_BS) and back to the camera
    (``methods.monoslam.camera_truth``, the slamfile truth) gives the file's camera pose again."""
    from fgfusion.methods.monoslam import camera_truth

    ct = camera_truth(full)
    raw = np.loadtxt(GT)
    np.testing.assert_allclose(ct.extras["position"], raw[:, 1:4], atol=1e-9)
    q_file = rot.conj(rot.normalize(raw[:, 4:8]))
    assert np.degrees(rot.angle_between(ct.quat_wxyz, q_file)).max() < 1e-5  # acos rounding


def test_zncc_matching_survives_an_exposure_change(full):
    """A patch of one real image searched in the same image after a gain/offset change (0.6·I + 40,
    an exposure step): zero-mean NCC finds it at the same pixel, raw SSD rejects it."""
    from kalman_baseline.monoslam import Camera, MonoSLAM, MonoSLAMParams

    img = full.camera.frame(40)
    dim = np.clip(0.6 * img.astype(float) + 40.0, 0, 255).astype(np.uint8)
    cam = Camera(full.camera.K, full.camera.dist, 752, 480)
    corners = cv2.goodFeaturesToTrack(img, 10, 0.05, 40, mask=None).reshape(-1, 2)
    S = np.diag([16.0, 16.0])  # a 4 px (1σ) search
    h = MonoSLAMParams().patch_half
    for name, want_found in (("zncc", True), ("ssd", False)):
        slam = MonoSLAM(cam, MonoSLAMParams(match_score=name))
        found = 0
        for u, v in np.round(corners).astype(int):
            if not (30 < u < 720 and 30 < v < 450):
                continue
            tmpl = img[v - h:v + h + 1, u - h:u + h + 1]
            assert slam._search(img, tmpl, np.array([u + 2.0, v - 1.0]), S) is not None  # same image: always
            z = slam._search(dim, tmpl, np.array([u + 2.0, v - 1.0]), S)
            if z is not None:
                assert np.abs(z - (u, v)).max() < 0.5
                found += 1
        assert (found >= 5) if want_found else (found == 0), (name, found)
    with pytest.raises(ValueError, match="match_score"):
        MonoSLAM(cam, MonoSLAMParams(match_score="ncc"))
    assert not MonoSLAM(cam, MonoSLAMParams(use_distortion=False)).cam.has_dist
