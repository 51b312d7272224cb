"""The thesis's MonoSLAM on real images: EuRoC MH_01's first 16 s of cam0 (320 hand-held frames,
``../shared/data/euroc_mh01_cam0``), against the truth (camera = body · T_BS).

Per resolution (native 752×480 and half, 376×240), on the same preloaded images in one process:

* MonoSLAM (kalman_baseline.monoslam, one BLAS thread as the ``monoslam`` method runs) and two
  peers: the project's KLT + rotation fit (``bench_monoslam.KltRotation``: frame-to-frame KLT,
  least-squares rotation of the bearings, chained) and OpenCV's two-view odometry
  (``findEssentialMat`` + ``recoverPose`` on KLT tracks of consecutive images, rotation only,
  chained);
* orientation error with the SLAM's world aligned by the first frame (a monocular SLAM's world
  is its first camera frame) and by the best-fit constant rotation; max; drift per 5 s (the
  relative rotation over each 5 s window against the truth's); frames/s of each (image loading
  excluded; medians of per-frame times also printed) and the ratios;
* at half resolution, what real images need, each switched off in turn and measured by the error
  it removes: the radial-tangential distortion in the measurement model, new patches where
  features leave the view, a well-spread map (grid) vs the strongest corners, zero-mean NCC
  (gain/offset invariant) vs raw SSD, and the motion prior (σ_a = 0.6, the old default);
* end to end: the MonoSLAM track (camera in its own world, with its covariance, written as an
  OpenVINS file) and the camera truth (TUM) through the ``slamfile`` kind, which synthesises an
  IMU from the truth with the thesis's noise; ``fg-batch``, ``ahrs-ekf`` and ``slam`` on it.

    python benchmarks/bench_monoslam_real.py              # both resolutions (~2 min quiet machine)
    python benchmarks/bench_monoslam_real.py --half-only  # half resolution only
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_monoslam import KltRotation  # noqa: E402

from fgfusion import datasets, estimators, metrics  # noqa: E402
from fgfusion import rotations as rot  # noqa: E402
from fgfusion.datapath import data_path  # noqa: E402
from fgfusion.io.trajectory import write_openvins, write_tum  # noqa: E402
from fgfusion.methods.monoslam import _single_thread_blas  # noqa: E402
from fgfusion.types import OrientationTrack  # noqa: E402
from kalman_baseline.monoslam import Camera, MonoSLAM, MonoSLAMParams  # noqa: E402

ROOT = data_path("euroc_mh01_cam0")


class EssentialOdometry:
    """Peer: OpenCV two-view geometry per consecutive pair — KLT tracks, ``findEssentialMat``
    (RANSAC, 1 px), ``recoverPose`` — rotation only, chained. Where a pair gives fewer than 8
    tracks or no pose, the rotation step is identity (counted in ``failures``). ``min_inliers``:
    the points ``recoverPose`` must find in front of both cameras; with the small baselines of
    20 Hz hand-held images most lie beyond its distance limit, and 1 is the peer's best
    (MH_01, 376×240: 3.2° RMSE at 1, 14.8° at 8, 15.2° at 20)."""

    def __init__(self, K, dist, min_inliers: int = 1):
        self.K, self.dist = K, np.asarray(dist, float)
        self.prev = None
        self.q = np.array([1.0, 0, 0, 0])
        self.failures = 0
        self.min_inliers = min_inliers

    def step(self, img):
        tic = time.perf_counter()
        if self.prev is not None:
            p = cv2.goodFeaturesToTrack(self.prev, 300, 0.01, 8)
            ok = False
            if p is not None and len(p) >= 8:
                n, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, img, p, None, winSize=(21, 21), maxLevel=3)
                good = st.ravel() == 1
                if good.sum() >= 8:
                    xa = cv2.undistortPoints(p[good], self.K, self.dist)
                    xb = cv2.undistortPoints(n[good], self.K, self.dist)
                    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), cv2.RANSAC, 0.999, 1.0 / self.K[0, 0])
                    if E is not None and E.shape[0] >= 3:
                        # several solutions come stacked (3k × 3); the first is RANSAC's best
                        n_inl, R, _, _ = cv2.recoverPose(E[:3], xa, xb, mask=mask)
                        if n_inl >= self.min_inliers:
                            # recoverPose: x_cur = R x_prev, so R_prev<-cur = Rᵀ
                            self.q = rot.normalize(rot.mul(self.q, rot.from_matrix(R.T)))
                            ok = True
            self.failures += not ok
        self.prev = img
        return self.q.copy(), time.perf_counter() - tic


def load(scale: float):
    seq = datasets.load(f"euroc:{ROOT}:camera_scale={scale}")[0]
    cam = seq.camera
    frames = [cam.frame(i) for i in range(len(cam))]
    q_nb, _, inside = metrics.resample(seq.truth, cam.t)
    assert inside.all()
    q_wc = rot.mul(q_nb, cam.q_imu_cam_wxyz)  # camera = body · T_BS
    return seq, frames, q_wc


def errors(q_slam: np.ndarray, q_wc: np.ndarray) -> dict:
    """Camera orientation errors, world aligned by the first frame and by the best fit."""
    e_first = np.degrees(rot.angle_between(rot.mul(q_wc[0], q_slam), q_wc))
    a = rot.average(rot.mul(q_wc, rot.conj(q_slam)))
    e_fit = np.degrees(rot.angle_between(rot.mul(a, q_slam), q_wc))
    return {"first": metrics.rmse(e_first), "fit": metrics.rmse(e_fit), "max": float(e_first.max()),
            "e_first": e_first}


def drift_per(t, q_slam, q_wc, every_s=5.0) -> list[tuple[float, float, float]]:
    """(start, end, deg): the relative rotation over each window against the truth's."""
    out = []
    t = t - t[0]
    starts = np.arange(0.0, t[-1], every_s)
    for a in starts:
        i, j = int(np.searchsorted(t, a)), int(min(np.searchsorted(t, a + every_s), len(t) - 1))
        if j <= i:
            continue
        rel_s = rot.mul(rot.conj(q_slam[i]), q_slam[j])
        rel_t = rot.mul(rot.conj(q_wc[i]), q_wc[j])
        out.append((float(t[i]), float(t[j]), float(np.degrees(rot.angle_between(rel_s, rel_t)))))
    return out


def run_monoslam(seq, frames, params: MonoSLAMParams | None = None):
    cam = seq.camera
    slam = MonoSLAM(Camera(cam.K, cam.dist, cam.width, cam.height), params or MonoSLAMParams())
    res, cpu = [], []
    for f, t in zip(frames, cam.t, strict=True):
        c0 = time.process_time()
        res.append(slam.step(f, float(t)))
        cpu.append(time.process_time() - c0)
    q = rot.canonical(np.array([r.q_wc for r in res]))
    secs = np.array([r.seconds for r in res])
    return q, (secs, np.array(cpu)), res


def run_peer(peer, frames):
    out, cpu = [], []
    for f in frames:
        c0 = time.process_time()
        out.append(peer.step(f))
        cpu.append(time.process_time() - c0)
    return np.array([o[0] for o in out]), (np.array([o[1] for o in out]), np.array(cpu))


def fmt_drift(d) -> str:
    return "  ".join(f"{a:4.1f}-{b:4.1f}s {v:5.2f}°" for a, b, v in d)


def resolution_block(scale: float, ablations: bool) -> dict:
    seq, frames, q_wc = load(scale)
    cam = seq.camera
    t = cam.t
    print(f"\n== EuRoC MH_01 cam0, {cam.width}x{cam.height}, {len(frames)} images over "
          f"{t[-1] - t[0]:.2f} s (truth: up to {np.degrees(rot.angle_between(q_wc, q_wc[:1])).max():.1f}° from "
          "the first frame) ==")
    q_ms, s_ms, res = run_monoslam(seq, frames)
    rows = {"monoslam": (q_ms, s_ms)}
    klt = KltRotation(cam.K, cam.dist)
    rows["klt+rotation-fit"] = run_peer(klt, frames)
    ess = EssentialOdometry(cam.K, cam.dist)
    rows["essential-matrix"] = run_peer(ess, frames)
    # frames/s on the wall clock and on the process's CPU clock (this machine is shared: the
    # wall clock counts the time other jobs hold the cores; the CPU clock does not)
    print(f"{'method':18s} {'RMSE first':>10s} {'RMSE fit':>9s} {'max':>7s} {'fps':>7s} {'cpu fps':>8s} "
          f"{'ms/frame':>9s}  drift per 5 s")
    out = {}
    for name, (q, (secs, cpu)) in rows.items():
        e = errors(q, q_wc)
        fps = len(frames) / secs.sum()
        cfps = len(frames) / max(cpu.sum(), 1e-9)
        out[name] = {**e, "fps": fps, "cpu_fps": cfps}
        print(f"{name:18s} {e['first']:9.3f}° {e['fit']:8.3f}° {e['max']:6.2f}° {fps:7.1f} {cfps:8.1f} "
              f"{1e3 * np.median(secs):8.2f}   {fmt_drift(drift_per(t, q, q_wc))}")
    m = out["monoslam"]
    for peer in ("klt+rotation-fit", "essential-matrix"):
        p = out[peer]
        print(f"monoslam / {peer}: error x{m['first'] / p['first']:.2f} (first-frame), "
              f"x{m['fit'] / p['fit']:.2f} (best fit); speed x{m['fps'] / p['fps']:.2f} "
              f"(CPU x{m['cpu_fps'] / p['cpu_fps']:.2f})")
    print(f"essential-matrix: {ess.failures} of {len(frames) - 1} pairs without a pose (identity step)")
    diverged = m["max"] > 5.0
    print(f"monoslam: {'DIVERGED' if diverged else 'no divergence'} (max {m['max']:.2f}°); map "
          f"{min(r.n_features for r in res[1:])}-{max(r.n_features for r in res)} features, "
          f"{np.mean([r.n_inliers for r in res[1:]]):.1f} inliers/image, "
          f"min {min(r.n_inliers for r in res[1:])}")
    if ablations:
        print(f"\n-- what real images need ({cam.width}x{cam.height}): each switched off, RMSE (first-frame) "
              "and what it removes --")
        base = m["first"]
        cases = [("distortion not modelled (plain pinhole)", dict(use_distortion=False)),
                 ("no new patches when features leave the view", dict(reinit_features=False)),
                 ("strongest corners, not spread (grid 1x1)", dict(grid=(1, 1))),
                 ("raw SSD matching, no gain/offset invariance", dict(match_score="ssd")),
                 ("stiff translation prior (sigma_a 0.6, old default)", dict(sigma_a=0.6))]
        for label, kw in cases:
            q, secs, r2 = run_monoslam(seq, frames, MonoSLAMParams(**kw))
            e = errors(q, q_wc)
            print(f"  {label:52s} RMSE {e['first']:8.3f}°  max {e['max']:7.2f}°  (removes "
                  f"{e['first'] - base:+.3f}°)  inliers/image {np.mean([x.n_inliers for x in r2[1:]]):.1f}")
    out["seq"], out["res"], out["q_ms"] = seq, res, q_ms
    return out


def end_to_end(block: dict) -> None:
    """MonoSLAM's track as the SLAM input of the ``slamfile`` kind (IMU synthesised from the
    truth), fused."""
    seq, res, q_ms = block["seq"], block["res"], block["q_ms"]
    cam = seq.camera
    with tempfile.TemporaryDirectory() as d:
        slam = OrientationTrack(cam.t.copy(), q_ms, np.array([r.cov_rot for r in res]), "slam",
                                extras={"position": np.array([r.r for r in res])}, name="monoslam")
        f_slam = write_openvins(Path(d) / "monoslam_openvins.txt", slam)
        q_wc = rot.mul(seq.truth.quat_wxyz, cam.q_imu_cam_wxyz)
        p_wc = seq.truth.extras["position"] + rot.rotate(seq.truth.quat_wxyz,
                                                         np.broadcast_to(cam.p_imu_cam, (len(seq.truth), 3)))
        f_gt = write_tum(Path(d) / "cam0_truth_tum.txt",
                         OrientationTrack(seq.truth.t, q_wc, frame="world"), positions=p_wc)
        fused = datasets.load(f"slamfile:{f_slam}:truth={f_gt}")[0]
        print(f"\n== end to end ({cam.width}x{cam.height}): MonoSLAM on the real images -> slamfile "
              f"(IMU synthesised from the truth, {fused.meta['rest_s']:.0f} s synthetic rest) -> fusion ==")
        span = (fused.imu.t >= cam.t[0]) & (fused.imu.t <= cam.t[-1])
        # (fuse-mtf also runs on it, but takes minutes on this shared machine: left out here)
        for name in ("slam", "ahrs-ekf", "fg-batch"):
            try:
                tic = time.perf_counter()
                tr = estimators.run(name, fused)
                dt = time.perf_counter() - tic
                s_all = metrics.score(tr, fused.truth)
                mask = np.zeros(len(fused.imu), bool)
                mask[span] = True
                q_t, _, ok = metrics.resample(fused.truth, tr.t)
                inside = (tr.t >= cam.t[0]) & (tr.t <= cam.t[-1]) & ok & tr.valid
                e = np.degrees(metrics.total_error(tr.quat_wxyz[inside], q_t[inside]))
                print(f"  {name:9s} total {s_all.total_rmse_deg:6.3f}° (whole run)   {metrics.rmse(e):6.3f}° over the "
                      f"16 s of images   heading {s_all.heading_rmse_deg:6.3f}°  incl {s_all.inclination_rmse_deg:6.3f}°"
                      f"   {dt:5.1f} s")
            except Exception as exc:  # noqa: BLE001 - a method of another area may fail: say so
                print(f"  {name:9s} failed: {type(exc).__name__}: {str(exc)[:140]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--half-only", action="store_true", help="half resolution only")
    args = ap.parse_args()
    if not ROOT.is_dir():
        sys.exit(f"data not found: {ROOT}")
    with _single_thread_blas():
        half = resolution_block(0.5, ablations=True)
        if not args.half_only:
            resolution_block(1.0, ablations=False)
        end_to_end(half)


if __name__ == "__main__":
    main()
