"""The all-real visual-inertial case (issue 11): EuRoC V1_01's real IMU with the ten runs of a real
monocular VI-SLAM (``trajectories/rpg_euroc_v101_vislam_ba``) and the Vicon truth.

    python benchmarks/bench_all_real.py [--runs 0-9] [--raw-truth] [--online] [--methods ...]

Per run: total / inclination RMSE of each method (heading-free methods scored after the best
constant heading, as VIO evaluations' "posyaw"), the SLAM also at its own keyframe stamps (what
the dataset's ORIGIN.md figure measures), and what the preparation found (camera-to-IMU, world,
clock offset ± σ); then mean and worst per method and the ratio of fg-batch to the better input.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from fgfusion import datapath, estimators, metrics
from fgfusion.bench import load_sequences

BASE = ["slam:sync=own-time", "ahrs-ekf", "ahrs-ekf-robust", "fuse-mtf", "fuse-mtf:sync=own-time,noise=adaptive",
        "fuse-mtf:ahrs=robust,sync=own-time", "fuse-mtf:ahrs=robust,sync=own-time,noise=adaptive",
        "fuse-augmented:ahrs=robust,sync=own-time,noise=adaptive", "fg-batch"]
ONLINE = ["fg-isam2", "fg-fixed-lag"]


def _runs(spec: str) -> list[int]:
    a, _, b = spec.partition("-")
    return list(range(int(a), int(b or a) + 1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="0-9")
    ap.add_argument("--raw-truth", action="store_true", help="without truth_tilt_fix")
    ap.add_argument("--online", action="store_true", help="also fg-isam2 and fg-fixed-lag")
    ap.add_argument("--methods", help="';'-separated method specs instead of the default set")
    ap.add_argument("--detail-runs", default="0", help="runs that also get the world σ, the hand-eye check "
                    "and the three-cornered hat (each costs two more smoother runs)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    root = datapath.data_root()
    methods = args.methods.split(";") if args.methods else BASE + (ONLINE if args.online else [])
    fix = "" if args.raw_truth else ":truth_tilt_fix=true"
    table: dict[str, list[tuple[float, float]]] = {}
    for r in _runs(args.runs):
        slam_file = root / f"trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate{r}.txt"
        seq = load_sequences([f"euroc:{root / 'euroc_v101_micro'}{fix}"], slam_file=str(slam_file),
                             slam_pose="body")[0]
        print(f"\nrun {r}: {len(seq.slam)} SLAM poses, {len(seq.imu)} IMU samples")
        for spec in methods:
            name, _, opts = spec.partition(":")
            kw = dict(kv.split("=") for kv in opts.split(",")) if opts else {}
            t0 = time.process_time()
            track = estimators.run(name, seq, **kw)
            cpu = time.process_time() - t0
            free = bool(np.asarray(track.extras.get("heading_free", False)).any())
            sc = metrics.score(track, seq.truth, align_heading=free)
            table.setdefault(spec, []).append((sc.total_rmse_deg, sc.inclination_rmse_deg))
            al = getattr(track, "alignment", None)
            note = al.summary() if al is not None else ""
            print(f"  {spec:45s} total {sc.total_rmse_deg:7.3f}°  incl {sc.inclination_rmse_deg:6.3f}°  "
                  f"NEES {sc.nees_mean if sc.nees_mean is not None else float('nan'):8.2f}  cpu {cpu:6.1f} s  {note}")
        # the SLAM at its own keyframe stamps (no interpolation between keyframes)
        slam = estimators.run("slam", seq, sync="own-time")
        q_t, _, inside = metrics.resample(seq.truth, slam.t)
        truth_kf = type(slam)(slam.t, q_t, frame=slam.frame, valid=inside & slam.valid, name="truth")
        sk = metrics.score(slam, truth_kf, align_heading=True)
        table.setdefault("slam at keyframes", []).append((sk.total_rmse_deg, sk.inclination_rmse_deg))
        print(f"  {'slam at its keyframe stamps':45s} total {sk.total_rmse_deg:7.3f}°  incl {sk.inclination_rmse_deg:6.3f}°")
        if r not in _runs(args.detail_runs):
            continue
        # the world rotation the graph estimated, with its σ (the marginal of A)
        from dataclasses import replace as _replace

        from fgfusion.graph import SmootherParams, smooth
        res = smooth(seq, SmootherParams(), mode="batch")
        if res.q_nav_slam_wxyz is not None:
            yaw = np.degrees(2 * np.arctan2(res.q_nav_slam_wxyz[3], res.q_nav_slam_wxyz[0]))
            sig = np.degrees(np.sqrt(np.diag(res.align_cov["q_nav_slam"]))) if "q_nav_slam" in res.align_cov else None
            print(f"  fg-batch world rotation: heading {yaw:.2f}° (σ per axis {np.round(sig, 3).tolist()}°)")
        # the camera-to-IMU rotation when the pose kind is not given (hand-eye): should be ≈ identity
        he = estimators.run("slam", _replace(seq, meta={**seq.meta, "slam_pose": "unknown"}), sync="own-time")
        print(f"  hand-eye with --slam-pose unknown: {he.alignment.summary()}")
        # three-cornered hat at the keyframes: truth, SLAM and the IMU-only graph are three
        # independent measurements of the inclination; their pairwise differences give each one's
        # error without trusting any of them (e_T² = (d_TS² + d_TI² − d_SI²) / 2, ...)
        imu_only = estimators.run("fg-batch", _replace(seq, slam=None))
        tk = slam.t[truth_kf.valid]
        d = {}
        for a, b, key in ((seq.truth, slam, "TS"), (seq.truth, imu_only, "TI"), (slam, imu_only, "SI")):
            qa, _, ia = metrics.resample(a, tk)
            qb, _, ib = metrics.resample(b, tk)
            ta = type(slam)(tk, qa, frame=slam.frame, valid=ia & ib)
            tb = type(slam)(tk, qb, frame=slam.frame)
            d[key] = metrics.score(ta, tb, align_heading=True).inclination_rmse_deg ** 2
        hat = {"truth": (d["TS"] + d["TI"] - d["SI"]) / 2, "slam": (d["TS"] + d["SI"] - d["TI"]) / 2,
               "imu-only graph": (d["TI"] + d["SI"] - d["TS"]) / 2}
        print("  three-cornered hat (inclination error of each, °): "
              + ", ".join(f"{k} {np.sqrt(max(v, 0.0)):.3f}" for k, v in hat.items()))
        table.setdefault("hat: truth's own inclination error", []).append((np.nan, np.sqrt(max(hat["truth"], 0.0))))
    print(f"\nover runs {args.runs} ({'raw truth' if args.raw_truth else 'truth_tilt_fix=true'}):")
    print(f"  {'method':45s} {'mean total':>10s} {'worst':>8s} {'mean incl':>10s} {'worst':>8s}")
    for spec, v in table.items():
        a = np.array(v)
        print(f"  {spec:45s} {np.nanmean(a[:, 0]) if np.isfinite(a[:, 0]).any() else np.nan:10.3f} "
              f"{np.nanmax(a[:, 0]) if np.isfinite(a[:, 0]).any() else np.nan:8.3f} {a[:, 1].mean():10.3f} {a[:, 1].max():8.3f}")
    if "fg-batch" in table:
        fg = np.array(table["fg-batch"])[:, 0]
        inputs = [np.array(table[k])[:, 0] for k in ("slam:sync=own-time", "slam at keyframes", "ahrs-ekf") if k in table]
        better = np.min(np.vstack(inputs), axis=0)
        print(f"\nfg-batch / the better input (SLAM interpolated, SLAM at its keyframes, ahrs-ekf), per run: "
              f"{np.round(fg / better, 3).tolist()} (worst {np.max(fg / better):.3f})")


if __name__ == "__main__":
    main()
