"""The thesis's fusion table on sim:thesis (seeds 0–4): covariance metric vs errors against truth,
alignment on/off, hold vs own-time, and each input's noise model checked against its real error.

    python benchmarks/thesis_fusion.py [--seeds 0-4] [--quick]

Prints markdown tables (means over seeds); docs/thesis-reproduction.md quotes them.
"""

from __future__ import annotations

import argparse

import numpy as np

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.sim import parse_seeds, simulate_thesis

METHODS = ["slam", "ahrs-ekf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex",
           "fuse-mtf", "fuse-t2t[elementwise]"]
# labels with a [variant] run the method with these extra parameters
VARIANTS = {"fuse-t2t[elementwise]": ("fuse-t2t", {"rho_mode": "elementwise"})}  # 4.10 as printed
THESIS = {"slam": 3.2344e-4, "ahrs-ekf": 2.1029e-5, "fuse-augmented": 1.3095e-5, "fuse-mmse": 1.3213e-5,
          "fuse-t2t": 1.9540e-5, "fuse-t2t-exact": None, "fuse-convex": 1.7874e-5, "fuse-mtf": 1.2697e-5,
          "fuse-t2t[elementwise]": 1.9540e-5}


def _scores(seq, name, **params):
    if name in VARIANTS:
        name, extra = VARIANTS[name]
        params = {**params, **extra}
    tr = estimators.run(name, seq, **params)
    return metrics.score(tr, seq.truth), tr


def _noise_check(seq, acc_offset="auto"):
    """Each input's claimed σ (per Euler axis, °) against its actual error RMS (°)."""
    from fgfusion.methods import fusion as mf
    inp = mf.prepare(seq, acc_offset=acc_offset)
    t = seq.imu.t
    truth_e = rot.euler_zyx(seq.truth.quat_wxyz)
    # AHRS measurement (inclinometer + compass) vs truth, claimed by R_AHRS
    z = inp.ahrs_inputs["z"]
    R1 = inp.ahrs_inputs["params"].R
    e1 = rot.wrap_angle(z - truth_e)
    moving = t >= t[0] + inp.ahrs_inputs.get("rest_s", 0.0)
    # SLAM measurement (aligned Euler) vs truth at its times
    q_t, _, _ = metrics.resample(seq.truth, inp.slam_nav.t)
    e2 = rot.wrap_angle(inp.slam.z - rot.euler_zyx(q_t))
    return {
        "ahrs_meas_claim": np.degrees(np.sqrt(np.diag(R1))),
        "ahrs_meas_rest": np.degrees(np.sqrt(np.mean(e1[~moving] ** 2, axis=0))),
        "ahrs_meas_motion": np.degrees(np.sqrt(np.mean(e1[moving] ** 2, axis=0))),
        "ahrs_meas_mean": np.degrees(np.mean(e1, axis=0)),
        "slam_rest_claim": np.degrees(np.sqrt(np.diag(inp.R_rest))),
        "slam_reported_claim": np.degrees(np.sqrt(np.mean(np.diagonal(inp.slam.R_track, axis1=1, axis2=2), axis=0))),
        "slam_actual": np.degrees(np.sqrt(np.mean(e2**2, axis=0))),
        "slam_mean": np.degrees(np.mean(e2, axis=0)),
        "align_ic_err": np.degrees(rot.angle_between(inp.alignment.q_imu_cam_wxyz, seq.meta["sim"]["q_imu_cam_wxyz"])),
        "align_ns_err": np.degrees(rot.angle_between(inp.alignment.q_nav_slam_wxyz, seq.meta["sim"]["q_nav_slam_wxyz"])),
        "window": inp.alignment.window_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--quick", action="store_true", help="skip the alignment-off and own-time runs")
    ap.add_argument("--acc-offset", default="auto", choices=["auto", "level", "none"],
                    help="the AHRS's accelerometer-offset handling (ahrs-ekf's acc_offset option) for "
                         "every method: 'level' subtracts the rest's offset, as the thesis's T2.5 did")
    ap.add_argument("--ahrs-r-sigma-deg", default=None,
                    help="override the AHRS's R (σ °, 'r/p/y'), e.g. its measured motion error")
    ap.add_argument("--sync", default="hold", choices=["hold", "own-time"])
    args = ap.parse_args()
    common = {"acc_offset": args.acc_offset}
    fusion_common = {"sync": args.sync}
    if args.ahrs_r_sigma_deg:
        fusion_common["ahrs_r_sigma_deg"] = args.ahrs_r_sigma_deg
    seeds = parse_seeds(args.seeds)
    rows = {m: [] for m in METHODS}
    rows_off = {m: [] for m in METHODS}
    rows_own = {m: [] for m in METHODS}
    checks = []
    for s in seeds:
        seq = simulate_thesis(s)
        for m in METHODS:
            extra = {} if m == "ahrs-ekf" else {k: v for k, v in fusion_common.items()
                                                 if m != "slam" or k == "sync"}
            if m == "ahrs-ekf" and args.ahrs_r_sigma_deg:
                extra = {"r_sigma_deg": args.ahrs_r_sigma_deg}
            rows[m].append(_scores(seq, m, **common, **extra)[0])
            if not args.quick:
                if m != "ahrs-ekf":
                    rows_off[m].append(_scores(seq, m, align=False, **common)[0])
                    rows_own[m].append(_scores(seq, m, sync="own-time", **common)[0])
        checks.append(_noise_check(seq, args.acc_offset))

    def mean(rs, f):
        v = [getattr(r, f) for r in rs if getattr(r, f) is not None]
        return float(np.mean(v)) if v else float("nan")

    print(f"## sim:thesis seeds {args.seeds}, acc_offset={args.acc_offset}, {fusion_common}: means over seeds\n")
    print("| method | thesis trace (rad²) | our trace (rad²) | total RMSE ° | heading ° | inclination ° | roll ° | pitch ° | yaw ° | NEES |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m in METHODS:
        th = THESIS[m]
        print(f"| {m} | {th if th is None else f'{th:.4e}'} | {mean(rows[m], 'mean_cov_trace_rad2'):.4e} | "
              f"{mean(rows[m], 'total_rmse_deg'):.2f} | {mean(rows[m], 'heading_rmse_deg'):.2f} | "
              f"{mean(rows[m], 'inclination_rmse_deg'):.2f} | {mean(rows[m], 'roll_rmse_deg'):.2f} | "
              f"{mean(rows[m], 'pitch_rmse_deg'):.2f} | {mean(rows[m], 'yaw_rmse_deg'):.2f} | "
              f"{mean(rows[m], 'nees_mean'):.1f} |")
    print("\nper seed, total RMSE ° (cov trace):")
    for m in METHODS:
        print(f"  {m:15s} " + "  ".join(f"{r.total_rmse_deg:5.2f} ({r.mean_cov_trace_rad2:.2e})" for r in rows[m]))
    # orderings per seed
    fus = [m for m in METHODS if m.startswith("fuse-") and m not in VARIANTS]
    ok = []
    for i in range(len(seeds)):
        c = {m: rows[m][i].mean_cov_trace_rad2 for m in METHODS}
        ok.append({
            "fusion<ahrs": all(c[m] < c["ahrs-ekf"] for m in fus),
            "ahrs<slam": c["ahrs-ekf"] < c["slam"],
            "aug~mmse(1%)": abs(c["fuse-augmented"] - c["fuse-mmse"]) <= 0.01 * c["fuse-mmse"],
            "mtf<=t2t,convex": c["fuse-mtf"] <= min(c["fuse-t2t"], c["fuse-convex"]),
            "fusion<both(total)": [m for m in fus if not rows[m][i].total_rmse_deg < min(
                rows["ahrs-ekf"][i].total_rmse_deg, rows["slam"][i].total_rmse_deg)],
        })
    print("\norderings per seed (covariance metric; last: fusion models NOT below both inputs' total RMSE):")
    for s, o in zip(seeds, ok, strict=True):
        print(f"  seed {s}: {o}")
    rank_cov = sorted(METHODS, key=lambda m: mean(rows[m], "mean_cov_trace_rad2"))
    rank_err = sorted(METHODS, key=lambda m: mean(rows[m], "total_rmse_deg"))
    print(f"\nranking by covariance: {rank_cov}\nranking by total RMSE: {rank_err}")
    if not args.quick:
        def table(title, columns, runs, cells):
            """A markdown table of the means over seeds, one row per method that ran."""
            print(f"\n## {title}, means over seeds\n")
            print("| method | " + " | ".join(columns) + " |")
            print("|" + "---|" * (len(columns) + 1))
            for m in METHODS:
                if runs[m]:
                    print(f"| {m} | " + " | ".join(cells(m)) + " |")

        def off(m, key, fmt):
            return format(mean(rows_off[m], key), fmt)

        table("alignment off (align=False: the SLAM's world taken as NED)",
              ["total RMSE °", "heading °", "inclination °", "trace (rad²)", "NEES"], rows_off,
              lambda m: [off(m, "total_rmse_deg", ".2f"), off(m, "heading_rmse_deg", ".2f"),
                         off(m, "inclination_rmse_deg", ".2f"), off(m, "mean_cov_trace_rad2", ".3e"),
                         off(m, "nees_mean", ".0f")])
        table("sync='own-time' (each SLAM sample once)", ["total RMSE °", "trace (rad²)", "trace, hold (rad²)"],
              rows_own, lambda m: [format(mean(rows_own[m], "total_rmse_deg"), ".2f"),
                                   format(mean(rows_own[m], "mean_cov_trace_rad2"), ".3e"),
                                   format(mean(rows[m], "mean_cov_trace_rad2"), ".3e")])
    print("\n## noise models: claimed σ vs actual error RMS per Euler axis (roll, pitch, yaw) °, mean over seeds\n")
    for k in ("ahrs_meas_claim", "ahrs_meas_rest", "ahrs_meas_motion", "ahrs_meas_mean", "slam_rest_claim",
              "slam_reported_claim", "slam_actual", "slam_mean"):
        v = np.mean([c[k] for c in checks], axis=0)
        print(f"  {k:20s} {np.round(v, 3)}")
    print(f"  alignment errors vs the simulator's hidden truth (°): camera-to-IMU "
          f"{[round(float(c['align_ic_err']), 2) for c in checks]}, world-to-nav "
          f"{[round(float(c['align_ns_err']), 2) for c in checks]}; windows {[c['window'] for c in checks]}")


if __name__ == "__main__":
    main()
