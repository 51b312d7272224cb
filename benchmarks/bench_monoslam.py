"""MonoSLAM on the rendered thesis experiment and on EuRoC V1_01's still frames.

Prints, per image size: orientation RMSE against the renderer's true camera orientation (the
SLAM's world is its first camera frame, so the first true camera pose aligns it exactly), the
``monoslam`` method's nav-frame scores (aligned against the truth and against the AHRS EKF over
the 20 s rest), feature counts over time, and frames per second of the filter alone (rendering
excluded and timed separately; one BLAS thread, as the ``monoslam`` method runs). A peer runs in the same process on the same images for the
speed and accuracy ratios: KLT tracking (``cv2.calcOpticalFlowPyrLK``) with a rotation-only fit
per image pair, chained ("accurate under pure rotation, drifts": docs/conventions.md, facts).
Then end to end: images + IMU -> monoslam -> fuse-mtf / fg-batch against ahrs-ekf alone.

    python benchmarks/bench_monoslam.py            # 320×240 and 640×480, whole experiment (~5 min)
    python benchmarks/bench_monoslam.py --quick    # 30 s of the experiment, 320×240 only
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.io.euroc import read_sensor_yaml
from fgfusion.methods.monoslam import _single_thread_blas, run_monoslam
from fgfusion.types import OrientationTrack
from kalman_baseline.monoslam import Camera, MonoSLAM, MonoSLAMParams

EUROC = data_path("euroc_v101_micro", "mav0")


class KltRotation:
    """Peer: frame-to-frame KLT + least-squares rotation of the bearing vectors (no map)."""

    def __init__(self, K, dist):
        self.K, self.dist = K, np.asarray(dist, float)
        self.prev = None
        self.pts = None
        self.q = np.array([1.0, 0, 0, 0])

    def _bearings(self, p):
        x = cv2.undistortPoints(p.reshape(-1, 1, 2), self.K, self.dist)[:, 0]
        b = np.column_stack([x, np.ones(len(x))])
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    def step(self, img):
        tic = time.perf_counter()
        if self.prev is not None and self.pts is not None and len(self.pts) >= 8:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, img, self.pts, None, winSize=(15, 15))
            ok = st.ravel() == 1
            if ok.sum() >= 6:
                a, b = self._bearings(self.pts[ok]), self._bearings(nxt[ok])
                r, _ = Rotation.align_vectors(a, b)  # a ≈ R b: previous-camera <- current-camera
                res = np.linalg.norm(a - r.apply(b), axis=1)
                keep = res < 3 * np.median(res) + 1e-9
                r, _ = Rotation.align_vectors(a[keep], b[keep])
                self.q = rot.normalize(rot.mul(self.q, rot.from_rotation(r)))
        self.pts = cv2.goodFeaturesToTrack(img, 150, 0.01, 10)
        self.prev = img
        return self.q.copy(), time.perf_counter() - tic


def run_rendered(width: int, height: int, duration_s: float | None, seed: int) -> dict:
    spec = f"sim:thesis:camera=1,width={width},height={height},seed={seed}"
    if duration_s:
        spec += f",duration_s={duration_s}"
    seq = datasets.load(spec)[0]
    cam = seq.camera
    slam = MonoSLAM(Camera(cam.K, cam.dist, cam.width, cam.height), MonoSLAMParams())
    peer = KltRotation(cam.K, cam.dist)
    q_s, q_p, res, t_peer, t_render = [], [], [], 0.0, 0.0
    for i in range(len(cam)):
        tic = time.perf_counter()
        img = cam.frame(i)
        t_render += time.perf_counter() - tic
        r = slam.step(img, float(cam.t[i]))
        res.append(r)
        q_s.append(r.q_wc)
        qp, dtp = peer.step(img)
        q_p.append(qp)
        t_peer += dtp
    qt = seq.meta["camera_truth"]["q_nav_cam_wxyz"]
    e_s = np.degrees(rot.angle_between(rot.mul(qt[0], np.array(q_s)), qt))
    e_p = np.degrees(rot.angle_between(rot.mul(qt[0], np.array(q_p)), qt))
    t_slam = sum(r.seconds for r in res)
    out = {"size": f"{width}x{height}", "frames": len(cam), "rmse_deg": metrics.rmse(e_s),
           "max_deg": float(e_s.max()), "peer_rmse_deg": metrics.rmse(e_p), "fps": len(cam) / t_slam,
           "peer_fps": len(cam) / t_peer, "render_fps": len(cam) / t_render,
           "per_frame_ms_median": 1e3 * float(np.median([r.seconds for r in res])), "seq": seq,
           "results": res}
    return out


def feature_table(res, t, every_s: float = 5.0) -> str:
    lines = ["   t[s]  map  visible  matched  inliers  added(total in bin)"]
    edges = np.arange(t[0], t[-1] + every_s, every_s)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = [r for r in res if a <= r.t < b]
        if not m:
            continue
        lines.append(f"  {a:5.0f}  {np.mean([r.n_features for r in m]):4.0f}  {np.mean([r.n_visible for r in m]):7.1f}"
                     f"  {np.mean([r.n_matched for r in m]):7.1f}  {np.mean([r.n_inliers for r in m]):7.1f}"
                     f"  {sum(r.n_added for r in m):5d}")
    return "\n".join(lines)


def slam_track_from(res, t) -> OrientationTrack:
    return OrientationTrack(np.asarray(t, float), rot.canonical(np.array([r.q_wc for r in res])),
                            np.array([r.cov_rot for r in res]), "slam", name="monoslam")


def end_to_end(seq, res) -> list[tuple[str, metrics.Scores | str]]:
    with_slam = dataclasses.replace(seq, slam=slam_track_from(res, seq.camera.t))
    rows = []
    for name in ("ahrs-ekf", "slam", "fuse-mtf", "fg-batch"):
        try:
            est = estimators.run(name, with_slam)
            rows.append((name, metrics.score(est, seq.truth)))
        except Exception as exc:  # a method of another area may not exist yet: say so
            rows.append((name, f"not available: {type(exc).__name__}: {str(exc)[:120]}"))
    return rows


def run_euroc() -> dict | None:
    cam0 = EUROC / "cam0"
    if not cam0.is_dir():
        return None
    rows = [ln.split(",") for ln in (cam0 / "data.csv").read_text().splitlines() if ln and ln[0] != "#"]
    t = np.array([int(r[0]) for r in rows]) * 1e-9
    frames = [cv2.imread(str(cam0 / "data" / r[1].strip()), cv2.IMREAD_GRAYSCALE) for r in rows]
    info = read_sensor_yaml(cam0 / "sensor.yaml")
    fu, fv, cu, cv = info["intrinsics"]
    K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]])
    dist = np.array(info["distortion_coefficients"])
    h, w = frames[0].shape
    slam = MonoSLAM(Camera(K, dist, w, h))
    res = [slam.step(f, ti - t[0]) for f, ti in zip(frames, t, strict=True)]
    q = np.array([r.q_wc for r in res])
    spread = np.degrees(rot.angle_between(q, rot.average(q)[None])).max()
    ang = rot.log(rot.mul(rot.conj(q[0]), q))
    tt = t - t[0]
    jit = [np.std(ang[:, k] - np.polyval(np.polyfit(tt, ang[:, k], 2), tt)) for k in range(3)]
    gt = np.loadtxt(EUROC / "state_groundtruth_estimate0" / "groundtruth_tum_openvins.txt")
    m = (gt[:, 0] >= t[0]) & (gt[:, 0] <= t[-1])
    qg = rot.xyzw_to_wxyz(gt[m, 4:8])
    gt_spread = np.degrees(rot.angle_between(qg, rot.average(qg)[None])).max()
    nav = None
    try:  # through the EuRoC loader and the registered method, against the Vicon truth
        seq = datasets.load(f"euroc:{EUROC.parent}")[0]
        nav = metrics.score(run_monoslam(seq, align="truth"), seq.truth)
    except Exception as exc:  # the loader belongs to another area
        nav = f"not available: {type(exc).__name__}: {str(exc)[:100]}"
    return {"nav": nav, "frames": len(frames), "spread_deg": spread, "jitter_deg": np.degrees(jit), "truth_spread_deg": gt_spread,
            "max_features": max(r.n_features for r in res), "mean_inliers": np.mean([r.n_inliers for r in res[1:]]),
            "fps": len(frames) / sum(r.seconds for r in res), "size": f"{w}x{h}"}


def main() -> None:
    with _single_thread_blas():  # as the monoslam method runs (see its docstring)
        _main()


def _main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 s of the experiment, 320x240 only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [(320, 240)] if args.quick else [(320, 240), (640, 480)]
    duration = 30.0 if args.quick else None
    first = None
    for w, h in sizes:
        r = run_rendered(w, h, duration, args.seed)
        first = first or r
        print(f"\n== rendered thesis experiment {r['size']}, {r['frames']} images ==")
        print(f"monoslam: RMSE {r['rmse_deg']:.3f}°, max {r['max_deg']:.3f}° vs true camera orientation; "
              f"{r['fps']:.1f} fps (median {r['per_frame_ms_median']:.1f} ms/frame)")
        print(f"peer KLT+rotation fit: RMSE {r['peer_rmse_deg']:.3f}°, {r['peer_fps']:.1f} fps  "
              f"(monoslam/peer: error ×{r['rmse_deg'] / r['peer_rmse_deg']:.2f}, speed ×{r['fps'] / r['peer_fps']:.2f})")
        print(f"renderer: {r['render_fps']:.1f} fps")
        print(feature_table(r["results"], r["seq"].camera.t))
    seq = first["seq"]
    print("\n== monoslam method (IMU body in NED, at the IMU stamps) ==")
    for align in ("truth", "ahrs"):
        # re-use the SLAM run: the method's alignment and resampling only
        import fgfusion.methods.monoslam as mm

        orig = mm.monoslam_track
        mm.monoslam_track = lambda s, **kw: slam_track_from(first["results"], s.camera.t)
        try:
            s = metrics.score(run_monoslam(seq, align=align), seq.truth)
        finally:
            mm.monoslam_track = orig
        print(f"align={align:5s}: total {s.total_rmse_deg:.3f}°  heading {s.heading_rmse_deg:.3f}°  "
              f"inclination {s.inclination_rmse_deg:.3f}°  mean cov trace {s.mean_cov_trace_rad2:.3g} rad²")
    print(f"\n== end to end ({first['size']}): images + IMU -> monoslam -> fusion, errors vs truth ==")
    for name, s in end_to_end(seq, first["results"]):
        if isinstance(s, str):
            print(f"{name:9s} {s}")
        else:
            print(f"{name:9s} total {s.total_rmse_deg:.3f}°  heading {s.heading_rmse_deg:.3f}°  "
                  f"inclination {s.inclination_rmse_deg:.3f}°")
    e = run_euroc()
    if e:
        print(f"\n== EuRoC V1_01 still frames ({e['frames']} images, {e['size']}) ==")
        print(f"spread {e['spread_deg']:.3f}° (Vicon truth over the same span: {e['truth_spread_deg']:.3f}°), "
              f"jitter about a quadratic trend {np.array2string(e['jitter_deg'], precision=3)}°, "
              f"map ≤ {e['max_features']}, {e['mean_inliers']:.1f} inliers/frame, {e['fps']:.1f} fps")
        n = e["nav"]
        print(n if isinstance(n, str) else
              f"monoslam (align=truth) vs Vicon over the camera span: total {n.total_rmse_deg:.3f}°, "
              f"heading {n.heading_rmse_deg:.3f}°, inclination {n.inclination_rmse_deg:.3f}°")


if __name__ == "__main__":
    main()
