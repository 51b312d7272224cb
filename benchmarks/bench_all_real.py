"""The all-real visual-inertial case (issues 11, 31): EuRoC V1_01's real IMU (no magnetometer) with
real monocular VI-SLAM runs and the Vicon truth, at two rates:

- keyframe rate (~1.5 Hz): the ten runs of ``trajectories/rpg_euroc_v101_vislam_ba``;
- camera rate (20 Hz, ~50 ms clock lag): the three runs of ``trajectories/rpg_euroc_v101_vislam_rp``.

    python benchmarks/bench_all_real.py [--kind keyframe|camera|both] [--runs 0-9] [--camera-runs 1,2,4]
        [--raw-truth] [--online] [--methods ...] [--extra ...] [--detail-runs 0] [--shift-ms 50]

Per run: total / inclination RMSE of each method (heading-free methods scored after the best
constant heading, as VIO evaluations' "posyaw"; every method scored over the SLAM stream's span, so
that the SLAM alone and the fusion are measured on the same samples), the SLAM also at its own pose
stamps, and what the preparation found (camera-to-IMU, world, clock offset ± σ, sync, AHRS); then
one table per run kind: every method per run and mean, and each fusion model's ratio to the better
input (the SLAM interpolated onto the IMU time line, ahrs-ekf; goal ≤ 0.7). The split the
fusion defaults were decided on (issue 31): keyframe runs 0–4 and camera run 1 (dev), keyframe runs
5–9 and camera runs 2 and 4 held out; the table marks the held-out columns with ``*``.
``--shift-ms D``: every fusion model on the first camera run again with the SLAM stamps shifted by
±D ms (the clock-offset search must absorb the shift).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace

import numpy as np

from fgfusion import datapath, estimators, metrics
from fgfusion.bench import load_sequences
from fgfusion.registry import parse_options

FUSION = ["fuse-mtf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex"]
BASE = ["slam:sync=own-time", "ahrs-ekf", *FUSION, "fg-batch"]
ONLINE = ["fg-isam2", "fg-fixed-lag"]
# the inputs a fusion model is compared with: the SLAM alone on the IMU time line (interpolated
# between its poses) and the AHRS alone; "slam at its stamps" is scored on other samples (its own
# pose times only) and is printed, not used for the ratio
INPUTS = ("slam:sync=own-time", "ahrs-ekf")
DEV = {"keyframe": {0, 1, 2, 3, 4}, "camera": {1}}


def _runs(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def _slam_file(root, kind: str, r: int):
    if kind == "keyframe":
        return root / f"trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate{r}.txt"
    return root / f"trajectories/rpg_euroc_v101_vislam_rp/stamped_traj_estimate{r}.txt"


def _load(root, kind: str, r: int, fix: str):
    return load_sequences([f"euroc:{root / 'euroc_v101_micro'}{fix}"], slam_file=str(_slam_file(root, kind, r)),
                          slam_pose="body")[0]


def slam_span_mask(seq) -> np.ndarray:
    """Truth samples inside the SLAM stream's span (first to last valid pose)."""
    ts = seq.slam.t[seq.slam.valid]
    return (seq.truth.t >= ts[0]) & (seq.truth.t <= ts[-1])


def run_method(spec: str, seq, mask):
    name, _, opts = spec.partition(":")
    kw = parse_options(opts)  # numbers as numbers (a raw split gave '0' to a float option)
    t0 = time.process_time()
    track = estimators.run(name, seq, **kw)
    cpu = time.process_time() - t0
    free = bool(np.asarray(track.extras.get("heading_free", False)).any())
    return track, metrics.score(track, seq.truth, mask, align_heading=free), cpu


def _detail(seq, slam, truth_kf) -> list[tuple[str, tuple[float, float]]]:
    """The world σ, the hand-eye check and the three-cornered hat (two more smoother runs)."""
    from fgfusion.graph import SmootherParams, smooth
    res = smooth(seq, SmootherParams(), mode="batch")
    if res.q_nav_slam_wxyz is not None:
        yaw = np.degrees(2 * np.arctan2(res.q_nav_slam_wxyz[3], res.q_nav_slam_wxyz[0]))
        sig = np.degrees(np.sqrt(np.diag(res.align_cov["q_nav_slam"]))) if "q_nav_slam" in res.align_cov else None
        print(f"  fg-batch world rotation: heading {yaw:.2f}° (σ per axis {np.round(sig, 3).tolist()}°)")
    # the camera-to-IMU rotation when the pose kind is not given (hand-eye): should be ≈ identity
    he = estimators.run("slam", replace(seq, meta={**seq.meta, "slam_pose": "unknown"}), sync="own-time")
    print(f"  hand-eye with --slam-pose unknown: {he.alignment.summary()}")
    # three-cornered hat at the poses: truth, SLAM and the IMU-only graph are three independent
    # measurements of the inclination; their pairwise differences give each one's error without
    # trusting any of them (e_T² = (d_TS² + d_TI² − d_SI²) / 2, ...)
    imu_only = estimators.run("fg-batch", replace(seq, slam=None))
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
    return [("hat: truth's own inclination error", (np.nan, np.sqrt(max(hat["truth"], 0.0))))]


def run_kind(kind: str, runs: list[int], methods: list[str], root, fix: str, detail_runs: list[int]) -> dict:
    table: dict[str, dict[int, tuple[float, float]]] = {}
    for r in runs:
        seq = _load(root, kind, r, fix)
        mask = slam_span_mask(seq)
        print(f"\n{kind} run {r}: {len(seq.slam)} SLAM poses, {len(seq.imu)} IMU samples, "
              f"scored over the SLAM's span ({int(mask.sum())} truth samples)")
        for spec in methods:
            track, sc, cpu = run_method(spec, seq, mask)
            table.setdefault(spec, {})[r] = (sc.total_rmse_deg, sc.inclination_rmse_deg)
            al = getattr(track, "alignment", None)
            note = al.summary() if al is not None else ""
            nees = sc.nees_mean if sc.nees_mean is not None else float("nan")
            print(f"  {spec:40s} total {sc.total_rmse_deg:7.3f}°  incl {sc.inclination_rmse_deg:6.3f}°  "
                  f"NEES {nees:9.2f}  cpu {cpu:6.1f} s  {note}")
        # the SLAM at its own pose stamps (no interpolation between poses)
        slam = estimators.run("slam", seq, sync="own-time")
        q_t, _, inside = metrics.resample(seq.truth, slam.t)
        truth_kf = type(slam)(slam.t, q_t, frame=slam.frame, valid=inside & slam.valid, name="truth")
        sk = metrics.score(slam, truth_kf, align_heading=True)
        table.setdefault("slam at its stamps", {})[r] = (sk.total_rmse_deg, sk.inclination_rmse_deg)
        print(f"  {'slam at its own stamps':40s} total {sk.total_rmse_deg:7.3f}°  incl {sk.inclination_rmse_deg:6.3f}°")
        if r in detail_runs:
            for key, v in _detail(seq, slam, truth_kf):
                table.setdefault(key, {})[r] = v
    return table


def print_table(kind: str, table: dict, runs: list[int], fix: str) -> None:
    dev = DEV[kind]
    cols = [f"{r}{'' if r in dev else '*'}" for r in runs]
    print(f"\n### {kind}-rate runs ({'raw truth' if not fix else 'truth_tilt_fix=true'}; total RMSE °, "
          f"* = held out)\n")
    print("| method | " + " | ".join(cols) + " | mean | mean dev | mean held out | worst ratio |")
    print("|---|" + "---|" * (len(cols) + 4))
    have = [k for k in INPUTS if k in table and all(r in table[k] for r in runs)]
    better = np.min([[table[k][r][0] for r in runs] for k in have], axis=0) if have else None
    for spec, v in table.items():
        tot = np.array([v.get(r, (np.nan, np.nan))[0] for r in runs])
        d = [t for r, t in zip(runs, tot) if r in dev]
        h = [t for r, t in zip(runs, tot) if r not in dev]
        ratio = f"{np.nanmax(tot / better):.2f}" if better is not None and np.isfinite(tot).any() else ""
        m = lambda x: f"{np.nanmean(x):.2f}" if len(x) and np.isfinite(x).any() else ""  # noqa: E731
        print(f"| {spec} | " + " | ".join(f"{t:.2f}" for t in tot) + f" | {m(tot)} | {m(d)} | {m(h)} | {ratio} |")
    if better is not None:
        print(f"\nthe better input per run: {np.round(better, 2).tolist()}; the ratio column is the worst "
              "run's method / better input (goal ≤ 0.7 for the fusion models)")


def shift_test(root, fix: str, run: int, shift_ms: float, methods: list[str]) -> None:
    """Each fusion model on a camera-rate run with the SLAM stamps shifted by ±shift_ms."""
    seq = _load(root, "camera", run, fix)
    mask = slam_span_mask(seq)
    print(f"\n### ±{shift_ms:g} ms shift of the SLAM stamps, camera run {run} (total RMSE °)\n")
    print(f"| method | −{shift_ms:g} ms | 0 | +{shift_ms:g} ms | max change | offsets found (ms) |")
    print("|---|---|---|---|---|---|")
    for spec in methods:
        err, offs = [], []
        for s in (-shift_ms, 0.0, shift_ms):
            sl = replace(seq.slam, t=seq.slam.t + s / 1000.0)
            track, sc, _ = run_method(spec, replace(seq, slam=sl), mask)
            err.append(sc.total_rmse_deg)
            al = getattr(track, "alignment", None)
            offs.append(np.nan if al is None else 1000.0 * al.time_offset_s)
        ch = max(abs(err[0] - err[1]), abs(err[2] - err[1]))
        print(f"| {spec} | {err[0]:.3f} | {err[1]:.3f} | {err[2]:.3f} | {ch:.3f} | "
              + " / ".join(f"{o:+.1f}" for o in offs) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=("keyframe", "camera", "both"), default="both")
    ap.add_argument("--runs", default="0-9", help="keyframe-rate runs")
    ap.add_argument("--camera-runs", default="1,2,4", help="camera-rate runs (1, 2, 4 are in ../shared)")
    ap.add_argument("--raw-truth", action="store_true", help="without truth_tilt_fix")
    ap.add_argument("--online", action="store_true", help="also fg-isam2 and fg-fixed-lag")
    ap.add_argument("--methods", help="';'-separated method specs instead of the default set")
    ap.add_argument("--extra", help="';'-separated method specs added to the default set")
    ap.add_argument("--detail-runs", default="", help="keyframe runs that also get the world σ, the hand-eye "
                    "check and the three-cornered hat (each costs two more smoother runs), e.g. 0")
    ap.add_argument("--shift-ms", type=float, default=0.0, help="also the ±shift test on the first camera run")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    root = datapath.data_root()
    methods = args.methods.split(";") if args.methods else BASE + (ONLINE if args.online else [])
    if args.extra:
        methods += args.extra.split(";")
    fix = "" if args.raw_truth else ":truth_tilt_fix=true"
    detail = _runs(args.detail_runs) if args.detail_runs else []
    tables = {}
    for kind, runs in (("keyframe", _runs(args.runs)), ("camera", _runs(args.camera_runs))):
        if args.kind in (kind, "both"):
            tables[kind] = (run_kind(kind, runs, methods, root, fix, detail if kind == "keyframe" else []), runs)
    for kind, (table, runs) in tables.items():
        print_table(kind, table, runs, fix)
    if args.shift_ms:
        shift_test(root, fix, _runs(args.camera_runs)[0], args.shift_ms,
                   [m for m in methods if m.startswith("fuse-")])


if __name__ == "__main__":
    main()
