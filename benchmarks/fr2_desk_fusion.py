"""The fusion models on a real SLAM trajectory: ORB-SLAM on TUM RGB-D fr2/desk as the SLAM stream,
an IMU synthesised from the sequence's ground truth with the thesis's sensor noise
(dataset kind ``slamfile``, card ``datasets/tum_fr2_desk.md``).

    python benchmarks/fr2_desk_fusion.py [--data DIR (default: <data root>/trajectories/evo_testdata)] [--seed 0]

Prints total / heading / inclination RMSE against the ground truth for slam, ahrs-ekf and the six
fusion models with default options (camera-to-IMU estimated, ``sync=auto``: own-time here, the SLAM
having no rest window); then the known mount; then the thesis's hold. The SLAM alone is printed both
held on the IMU time line (``slam``) and at its own stamps (``slam:sync=own-time``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.registry import parse_options

METHODS = ["slam", "slam:sync=own-time", "ahrs-ekf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex",
           "fuse-mtf"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(data_path("trajectories", "evo_testdata")))
    ap.add_argument("--slam", default="fr2_desk_ORB.txt")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="estimate,known,hold")
    args = ap.parse_args()
    spec = f"slamfile:{args.data}/{args.slam}:truth=fr2_desk_groundtruth.txt,seed={args.seed}"
    seq = datasets.load(spec)[0]
    print(f"{spec}: {len(seq.imu)} IMU samples, {len(seq.slam)} SLAM samples, "
          f"{100 * (~seq.truth.valid).mean():.1f} % truth invalid (capture dropouts)\n")
    variants = {"estimate": {}, "known": {"camera_to_imu": "known"}, "hold": {"sync": "hold"}}
    for v in args.variants.split(","):
        params = variants[v]
        print(f"### {v}: {params or 'defaults (camera-to-IMU estimated, sync auto)'}\n")
        print("| method | total RMSE ° | heading ° | inclination ° | trace (rad²) | NEES | s |")
        print("|---|---|---|---|---|---|---|")
        for method in METHODS:
            m, _, opts = method.partition(":")
            p = {} if m == "ahrs-ekf" else {**params, **parse_options(opts)}
            if m == "slam" and ("sync" in params or (opts and v != "estimate")):
                continue
            if m == "ahrs-ekf" and v != "estimate":
                continue
            t0 = time.perf_counter()
            tr = estimators.run(m, seq, **p)
            dt = time.perf_counter() - t0
            s = metrics.score(tr, seq.truth)
            print(f"| {method} | {s.total_rmse_deg:.2f} | {s.heading_rmse_deg:.2f} | {s.inclination_rmse_deg:.2f} | "
                  f"{s.mean_cov_trace_rad2:.3e} | {s.nees_mean:.0f} | {dt:.1f} |")
            al = getattr(tr, "alignment", None)
        if al is not None:
            err = np.degrees(rot.angle_between(al.q_imu_cam_wxyz, seq.meta["q_imu_cam_wxyz"]))
            print(f"\nalignment: window {al.window_s[1] - al.window_s[0]:.1f} s, camera-to-IMU {al.camera_to_imu} "
                  f"({err:.2f}° from the nominal mount), world residual {np.degrees(al.info.get('world_rms_rad', np.nan)):.2f}°")
            print(f"slam: {al.summary()}\n")


if __name__ == "__main__":
    main()
