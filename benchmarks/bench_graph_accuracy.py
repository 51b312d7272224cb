"""Accuracy of the factor-graph smoother on sim:thesis (seeds 0–4) against the thesis's AHRS EKF
and fusion models, and its estimates of the simulator's hidden parameters.

    python benchmarks/bench_graph_accuracy.py [--seeds 0 1 2 3 4] [--all-thesis]

Prints per seed and the mean: total RMSE (deg) of each method; the errors of the estimated
SLAM-world -> nav rotation, camera -> IMU rotation (deg) and mean gyro bias (°/s, worst axis);
and the ratio of fg-batch's RMSE to the best thesis fusion model's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams, smooth
from fgfusion.sim.thesis import simulate_thesis

THESIS_FUSION = ["fuse-augmented", "fuse-mmse", "fuse-mtf"]
THESIS_ALL = ["fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex", "fuse-mtf"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--all-thesis", action="store_true", help="all six thesis fusion models (slow)")
    args = ap.parse_args()
    fusion = THESIS_ALL if args.all_thesis else THESIS_FUSION
    methods = ["fg-batch", "fg-isam2", "fg-fixed-lag", "ahrs-ekf", "slam"] + fusion
    rows = {m: [] for m in methods}
    hidden = []
    for seed in args.seeds:
        seq = simulate_thesis(seed)
        sim = seq.meta["sim"]
        for m in methods:
            t0 = time.perf_counter()
            if m.startswith("fg-"):
                mode = {"fg-batch": "batch", "fg-isam2": "isam2", "fg-fixed-lag": "fixed_lag"}[m]
                res = smooth(seq, SmootherParams(), mode)
                tr = res.track
                if m == "fg-batch" or m == "fg-isam2":
                    hidden.append((seed, m,
                                   np.degrees(rot.angle_between(res.q_nav_slam_wxyz, sim["q_nav_slam_wxyz"])),
                                   np.degrees(rot.angle_between(res.q_imu_cam_wxyz, sim["q_imu_cam_wxyz"])),
                                   np.abs(np.degrees(res.final_bias_rad_s.mean(0) - sim["gyro_bias_rad_s"])).max(),
                                   np.degrees(res.mag_inclination_rad)))
            else:
                tr = estimators.run(m, seq)
            sc = metrics.score(tr, seq.truth)
            rows[m].append((sc.total_rmse_deg, sc.nees_mean, time.perf_counter() - t0))
        print(f"seed {seed}: " + "  ".join(f"{m} {rows[m][-1][0]:.3f}" for m in methods), flush=True)
    print("\nmethod            total RMSE deg (mean over seeds)   NEES mean   time s")
    for m in methods:
        a = np.array([(r[0], np.nan if r[1] is None else r[1], r[2]) for r in rows[m]])
        print(f"{m:16s}  {a[:, 0].mean():8.3f}  (per seed {' '.join(f'{x:.3f}' for x in a[:, 0])})"
              f"   {np.nanmean(a[:, 1]) if np.isfinite(a[:, 1]).any() else float('nan'):7.2f}   {a[:, 2].mean():6.2f}")
    best = min(fusion, key=lambda m: np.mean([r[0] for r in rows[m]]))
    fb = np.mean([r[0] for r in rows["fg-batch"]])
    fbest = np.mean([r[0] for r in rows[best]])
    print(f"\nfg-batch / best thesis fusion model ({best}): {fb / fbest:.3f}  (must be <= 0.5)")
    for m in ("fg-isam2", "fg-fixed-lag"):
        e = np.mean([r[0] for r in rows[m]])
        print(f"{m}: {e:.3f} deg, between fg-batch {fb:.3f} and {best} {fbest:.3f}: {fb <= e <= fbest}")
    print("\nhidden parameters: seed, solver, |A err| deg, |C err| deg, max|bias err| deg/s, inclination deg (true 46.5)")
    for h in hidden:
        print(f"  {h[0]} {h[1]:9s} {h[2]:.3f} {h[3]:.3f} {h[4]:.4f} {h[5]:.2f}")
    arr = np.array([h[2:5] for h in hidden if h[1] == "fg-batch"])
    print(f"fg-batch worst over seeds: A {arr[:, 0].max():.3f} deg (<0.5), C {arr[:, 1].max():.3f} deg (<0.5), "
          f"bias {arr[:, 2].max():.4f} deg/s (<0.05)")


if __name__ == "__main__":
    main()
