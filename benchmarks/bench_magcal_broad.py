"""Magnetometer calibration on BROAD (issue 25): the graph's joint calibration and VQF given a calibration.

For every trial: the raw field's norm spread over the moving samples (what ``mag_calibration="auto"``
decides on: below 3 % the graph is the plain one, bit for bit). Then, on the trials given:

* fg-batch with ``mag_calibration=off`` vs the default ``auto`` (total RMSE over the movement);
* VQF on the raw field vs VQF on the field calibrated by ``fgfusion.magnetometer`` from the trial's
  **first half** only (attitude fit on the IMU-only factor graph, as ``fgfusion calibrate --mag
  --span 0:50%``), both scored on the **second half** of the movement.

    python benchmarks/bench_magcal_broad.py --trials 32+33+35+36 [--methods fg-batch,vqf]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgfusion import datasets, estimators, metrics
from fgfusion.datapath import data_path
from fgfusion.graph.imu_only import calibrate_sequence
from fgfusion.magnetometer import joint, regimes
from fgfusion.magnetometer.model import apply_to_sequence


def second_half_mask(seq):
    t = seq.imu.t - seq.imu.t[0]
    return np.asarray(seq.meta["score_mask"], bool) & (t > 0.5 * seq.duration_s)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(data_path("broad")),
                    help="the BROAD folder (default: the data root's broad/, fgfusion.datapath)")
    ap.add_argument("--trials", default="32+33+35+36")
    ap.add_argument("--methods", default="fg-batch,vqf", help="fg-batch and/or vqf (and other peers)")
    ap.add_argument("--spread-only", action="store_true", help="only the auto decision for every trial")
    args = ap.parse_args(argv)
    if args.spread_only:
        print("trial  moving-norm spread %  auto")
        for seq in datasets.load(f"broad:{args.data}"):
            mv = regimes.moving_samples(seq.imu)
            s = regimes.norm_spread_pct(seq.imu.mag[mv])
            print(f"{seq.name[:40]:40s} {s:6.2f}  {'calibrate' if s >= joint.MIN_NORM_SPREAD_PCT else 'off (plain graph)'}")
        return 0
    methods = args.methods.split(",")
    rows = []
    for seq in datasets.load(f"broad:{args.data}:trials={args.trials}"):
        row = {"trial": seq.name[:2]}
        mask2 = second_half_mask(seq)
        if "fg-batch" in methods:
            for mc in ("off", "auto"):
                t0 = time.perf_counter()
                res = estimators.run("fg-batch", seq, full=True, mag_calibration=mc)
                row[f"fg-batch {mc}"] = metrics.score(res.track, seq.truth, seq.meta["score_mask"]).total_rmse_deg
                row[f"fg-batch {mc} s"] = time.perf_counter() - t0
                if mc == "auto":
                    info = res.info.get("mag_calibration", {})
                    row["applied"] = info.get("applied")
                    row["b"] = info.get("hard_iron_uT")
                    row["b_sigma"] = None if info.get("sigma") is None else info["sigma"][:3]
        peers = [m for m in methods if m != "fg-batch"]
        if peers:
            cal = calibrate_sequence(seq, t_to=0.5 * seq.duration_s)
            seq_cal = apply_to_sequence(seq, cal)
            row["cal first half b"] = cal.hard_iron_uT.round(1).tolist()
            row["pays"] = cal.pays
            row["spread raw->cal"] = (round(cal.fit["norm_spread_raw_pct"], 2), round(cal.fit["norm_spread_cal_pct"], 2))
            for m in peers:
                raw = metrics.score(estimators.run(m, seq), seq.truth, mask2).total_rmse_deg
                calibrated = metrics.score(estimators.run(m, seq_cal), seq.truth, mask2).total_rmse_deg
                row[f"{m} raw (2nd half)"] = raw
                row[f"{m} calibrated (2nd half)"] = calibrated
        rows.append(row)
        print(row, flush=True)
    keys = [k for k in rows[0] if isinstance(rows[0][k], float)]
    print("\n| trial | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for r in rows:
        print(f"| {r['trial']} | " + " | ".join(f"{r[k]:.2f}" for k in keys) + " |")
    print("| mean | " + " | ".join(f"{np.mean([r[k] for r in rows]):.2f}" for k in keys) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
