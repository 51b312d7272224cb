"""The online graph modes (fg-isam2, fg-fixed-lag) against their peers, on every real case (issue 30).

    python benchmarks/bench_online.py [--sections all-real,offset,broad,future-cut,live] [--kf-runs 0-9] [--rp-runs 1,2,4]
        [--pose body|unknown] [--trials 01+02+...] [--broad-methods vqf,fg-batch,fg-isam2,fg-fixed-lag]

* **all-real**: EuRoC V1_01's real IMU with the real VI-SLAM runs, keyframe rate
  (``trajectories/rpg_euroc_v101_vislam_ba``, ~1.5 Hz) and camera rate
  (``trajectories/rpg_euroc_v101_vislam_rp``, 20 Hz, ~50 ms behind the IMU). No magnetometer: every
  heading is a gauge, so every method is scored after its best constant heading (VIO's "posyaw"),
  over the whole recording and over the SLAM's span (where the SLAM itself is scored: before its
  first pose an online mode has only the gyro's dead reckoning for heading, a smoother has the
  SLAM's later poses). The ratio is the online mode over the better input (the SLAM, ahrs-ekf)
  on the SLAM's span. ``--pose unknown``: the poses' kind not said, so the mount is estimated.
* **offset**: the running clock offset of fg-isam2 (known at, estimate, σ) on a camera-rate run
  against fg-batch's whole-recording estimate.
* **broad**: BROAD's shared trials, total RMSE over its movement phases, the split the graph's
  settings were chosen on (dev: 01 04 06 10 15 21 24 26 28 30 32) and the rest held out.
* **future-cut**: every online method's largest change of its estimates before a cut (less its
  declared look-ahead) against the uncut recording: BROAD 33's first 50 s (a magnet brought to
  the board at ~40.5 s, inside the protocol's rest; a two-regime calibration applied, the cut
  0.2 s after its switch) and EuRoC V1_01 + a keyframe-rate VI-SLAM cut at 110 s. 0 up to
  round-off is causal (issue 30 item 1; tests/test_online_causal.py asserts < 1e-4°).
* **live**: ``fgfusion record --live fg-isam2 | fg-fixed-lag --rate 400`` against the emulated
  board at real time (speed 1, ``--live-s`` s): recorded %, estimated %, latency p50/p99; the same
  samples pushed one by one against the offline mode on them (max difference) and the truth.
"""

from __future__ import annotations

import argparse
import logging
import re
import time

import numpy as np

from fgfusion import datapath, estimators, metrics
from fgfusion.bench import load_sequences

DEV = ("01", "04", "06", "10", "15", "21", "24", "26", "28", "30", "32")
ALL_REAL = ("slam", "ahrs-ekf", "fg-batch", "fg-isam2", "fg-fixed-lag")


def _ints(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def _euroc(kind: str, run: int, pose: str):
    root = datapath.data_root()
    f = (root / f"trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate{run}.txt" if kind == "keyframe"
         else root / f"trajectories/rpg_euroc_v101_vislam_rp/stamped_traj_estimate{run}.txt")
    return load_sequences([f"euroc:{root / 'euroc_v101_micro'}:truth_tilt_fix=true"], slam_file=str(f),
                          slam_pose=pose)[0]


def all_real(kf_runs, rp_runs, pose: str) -> None:
    print(f"\n## all-real: EuRoC V1_01 + real VI-SLAM (poses: {pose}); total RMSE °, best constant heading")
    print(f"{'run':>12s} " + " ".join(f"{m:>13s}" for m in ALL_REAL) + "   isam2/better fixed-lag/better  (SLAM span; whole)")
    summary: dict[str, dict[str, list]] = {}
    for kind, runs in (("keyframe", kf_runs), ("camera", rp_runs)):
        for r in runs:
            seq = _euroc(kind, r, pose)
            span = None
            row, whole = {}, {}
            for m in ALL_REAL:
                tr = estimators.run(m, seq, **({"sync": "own-time"} if m == "slam" else {}))
                if m == "slam":
                    span = (seq.truth.t >= tr.t[0]) & (seq.truth.t <= tr.t[-1])
                row[m] = metrics.score(tr, seq.truth, span, align_heading=True).total_rmse_deg
                whole[m] = metrics.score(tr, seq.truth, align_heading=True).total_rmse_deg
            better = min(row["slam"], row["ahrs-ekf"])
            ri, rf = row["fg-isam2"] / better, row["fg-fixed-lag"] / better
            s = summary.setdefault(kind, {})
            for m in ALL_REAL:
                s.setdefault(m, []).append(row[m])
                s.setdefault(m + " whole", []).append(whole[m])
            s.setdefault("isam2/better", []).append(ri)
            s.setdefault("fixed-lag/better", []).append(rf)
            print(f"{kind[:3] + ' ' + str(r):>12s} " + " ".join(f"{row[m]:6.3f};{whole[m]:6.3f}" for m in ALL_REAL)
                  + f"   {ri:6.3f}        {rf:6.3f}", flush=True)
    for kind, s in summary.items():
        print(f"{kind}-rate mean (SLAM span): " + ", ".join(f"{m} {np.mean(s[m]):.3f}" for m in ALL_REAL)
              + "; whole recording: " + ", ".join(f"{m} {np.mean(s[m + ' whole']):.3f}" for m in ALL_REAL))
        print(f"  online / better input, worst run: fg-isam2 {np.max(s['isam2/better']):.3f}, "
              f"fg-fixed-lag {np.max(s['fixed-lag/better']):.3f} (mean {np.mean(s['isam2/better']):.3f}, "
              f"{np.mean(s['fixed-lag/better']):.3f})")


def offset_over_time(run: int) -> None:
    from fgfusion.graph import SmootherParams, smooth
    seq = _euroc("camera", run, "body")
    batch = smooth(seq, SmootherParams(covariance=False), "batch").track.alignment
    online = smooth(seq, SmootherParams(covariance=False), "isam2").track.alignment
    hist = online.info.get("time_offset_history", [])
    t0 = float(seq.slam.t[0])
    print(f"\n## running clock offset, camera-rate run {run}: fg-batch (whole recording) "
          f"{1e3 * batch.time_offset_s:+.2f} ms; fg-isam2's estimates as known (causal)")
    print(f"{'s of SLAM':>10s} {'offset ms':>10s} {'σ ms':>7s} {'pairs':>6s} {'− batch ms':>11s}")
    for tk, d, sg, n in hist:
        print(f"{tk - t0:10.2f} {1e3 * d:+10.2f} {1e3 * sg:7.2f} {n:6d} {1e3 * (d - batch.time_offset_s):+11.2f}")
    late = [abs(d - batch.time_offset_s) for tk, d, _, _ in hist if tk - t0 >= 30.0]
    if late:
        print(f"after 30 s of SLAM: worst |online − batch| {1e3 * max(late):.2f} ms (target ≤ 5 ms)")


def broad(trials: str | None, methods: list[str]) -> None:
    from fgfusion.io import broad as broad_io
    seqs = broad_io.load(datapath.data_path("broad"), trials=trials)
    print(f"\n## BROAD ({len(seqs)} trials): total RMSE ° over the movement phases; dev = {'+'.join(DEV)}")
    print(f"{'trial':>6s} {'half':>8s} " + " ".join(f"{m:>13s}" for m in methods))
    rows = []
    for s in seqs:
        num = re.search(r"(\d\d)_", s.name + "_").group(1)
        r = {}
        for m in methods:
            t0 = time.process_time()
            tr = estimators.run(m, s)
            r[m] = metrics.score(tr, s.truth, s.meta["score_mask"]).total_rmse_deg
            r[m + " cpu"] = time.process_time() - t0
        half = "dev" if num in DEV else "held-out"
        rows.append((num, half, r))
        print(f"{num:>6s} {half:>8s} " + " ".join(f"{r[m]:13.3f}" for m in methods), flush=True)
    for name, sel in (("all", lambda h: True), ("dev", lambda h: h == "dev"), ("held-out", lambda h: h != "dev")):
        rs = [r for _, h, r in rows if sel(h)]
        if not rs:
            continue
        mean = {m: float(np.mean([r[m] for r in rs])) for m in methods}
        line = f"{name:>9s} ({len(rs)}): " + ", ".join(f"{m} {mean[m]:.3f}" for m in methods)
        if "vqf" in mean and "fg-isam2" in mean:
            line += f"; fg-isam2/vqf {mean['fg-isam2'] / mean['vqf']:.3f}"
        if "fg-batch" in mean and "fg-fixed-lag" in mean:
            line += f"; fg-fixed-lag/fg-batch {mean['fg-fixed-lag'] / mean['fg-batch']:.3f}"
        print(line)
    if "vqf" in methods and "fg-isam2" in methods:
        worse = [(n, r["fg-isam2"] - r["vqf"]) for n, _, r in rows if r["fg-isam2"] - r["vqf"] > 0.5]
        print("fg-isam2 more than 0.5° worse than VQF on: " + (", ".join(f"{n} (+{d:.2f})" for n, d in worse) or "none"))


def future_cut() -> None:
    from fgfusion.bench import cut_sequence, future_cut_change
    from fgfusion.io import broad as broad_io
    from fgfusion.magnetometer import model as magmodel
    methods = ["vqf", "madgwick", "mahony", "ahrs-ekf", "fg-isam2", "fg-fixed-lag", "madgwick-ahrs", "mahony-ahrs",
               "fusion", "ahrs-ekf-robust"]
    whole = broad_io.load(datapath.data_path("broad", "33_disturbed_attached_magnet_2cm.hdf5"))[0]
    seq = cut_sequence(whole, 50.0)
    t = seq.imu.t - seq.imu.t[0]
    before, after = seq.imu.mag[(t > 30.0) & (t < 39.5)], seq.imu.mag[(t > 42.5) & (t < 44.0)]
    clean = float(np.median(np.linalg.norm(before, axis=1)))
    cal = magmodel.MagCalibration(np.median(after, 0) - np.median(before, 0), np.eye(3), method="attitude",
                                  field_uT=clean, raw_norm_uT=clean, source="BROAD 33's rests")
    on = np.flatnonzero(np.any(magmodel.apply_to_sequence(seq, cal, only_if_pays=False, decision="smoothed").imu.mag
                               != seq.imu.mag, axis=1))
    t_cut = float(t[on[0]]) + 0.2
    euroc = _euroc("keyframe", 0, "body")
    print("\n## future cut: max change (°) of the estimates before the cut less the look-ahead")
    print(f"{'method':>16s} {'look-ahead':>10s} {'prep s':>7s} {f'BROAD 33 @ {t_cut:.2f} s':>18s} {'EuRoC+VI-SLAM @ 110 s':>22s}")
    for m in methods:
        d_b, tr = future_cut_change(m, seq, t_cut, lambda s: magmodel.apply_to_sequence(s, cal, only_if_pays=False))
        d_e, _ = future_cut_change(m, euroc, 110.0)
        prep = "-" if tr.preparation_s is None else f"{tr.preparation_s:.2f}"
        print(f"{m:>16s} {tr.lookahead_s:>10.2f} {prep:>7s} {d_b:>18.2e} {d_e:>22.2e}", flush=True)


def live_figures(seconds: float) -> None:
    import io
    from contextlib import redirect_stdout
    from tempfile import TemporaryDirectory

    from fgfusion.cli import main as cli_main
    from fgfusion.device.emulator import InemoEmulator
    from fgfusion.sim.thesis import simulate_thesis
    seq = simulate_thesis(1, duration_s=seconds + 20.0, rate_hz=400.0, rest_s=3.0)
    print(f"\n## live: record --live METHOD --rate 400 against the emulated board, speed 1, {seconds:g} s")
    with TemporaryDirectory() as tmp:
        for m in ("fg-isam2", "fg-fixed-lag"):
            buf = io.StringIO()
            with InemoEmulator(seq.imu, speed=1) as emu, redirect_stdout(buf):
                cli_main(["record", "--port", emu.port, "--out", f"{tmp}/{m}.log", "--duration", str(seconds),
                          "--quiet", "--rate", "400", "--live", f"{m}:rest_s=3,declination_deg=4.5",
                          "--rerun", f"{tmp}/{m}.rrd"])
            print(next(s for s in buf.getvalue().splitlines() if s.startswith("live ")), flush=True)
    # the same samples pushed one by one: against the offline mode on them and the simulated truth
    import numpy as np

    from fgfusion import rotations as rot
    from fgfusion.device import live
    from fgfusion.graph.params import SmootherParams
    from fgfusion.graph.smoother import smooth
    from fgfusion.types import ImuData, Sequence
    imu = seq.imu.slice(0, int(400 * min(seconds + 3.0, seq.imu.t[-1])))
    truth = seq.truth.quat_wxyz[:len(imu)]
    src = Sequence(ImuData(imu.t - imu.t[0], imu.gyr, imu.acc, imu.mag, frame="FRD"), name="live", nav_frame="NED",
                   meta={"rest_s": 3.0})
    print(f"{'method':>14s} {'live vs offline max °':>22s} {'median error live °':>20s} {'offline °':>10s}")
    for m, mode in (("fg-isam2", "isam2"), ("fg-fixed-lag", "fixed_lag")):
        est = live.make_estimator(f"{m}:rest_s=3,declination_deg=4.5", rate_hz=400)
        got = []
        for k in range(len(imu)):
            got.extend(est.push(live.LiveSample(float(imu.t[k]), imu.gyr[k], imu.acc[k], imu.mag[k])))
        got.extend(est.finish())
        q = np.array([e.quat_wxyz for e in got])
        ref = smooth(src, SmootherParams(rest_s=3.0, mag_declination_rad=np.radians(4.5), profile="real"), mode=mode)
        d = np.degrees(rot.angle_between(q, ref.track.quat_wxyz))
        e_live = np.median(np.degrees(rot.angle_between(q, truth)))
        e_off = np.median(np.degrees(rot.angle_between(ref.track.quat_wxyz, truth)))
        print(f"{m:>14s} {d.max():>22.2e} {e_live:>20.3f} {e_off:>10.3f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="all-real,offset,broad")
    ap.add_argument("--kf-runs", default="0-9")
    ap.add_argument("--rp-runs", default="1,2,4")
    ap.add_argument("--pose", default="body", choices=("body", "unknown"))
    ap.add_argument("--offset-run", type=int, default=1)
    ap.add_argument("--trials", default=None, help="BROAD trials, e.g. 01+02 (default: all)")
    ap.add_argument("--broad-methods", default="vqf,fg-batch,fg-isam2,fg-fixed-lag")
    ap.add_argument("--live-s", type=float, default=15.0, help="board seconds of the live section")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    sections = args.sections.split(",")
    if "all-real" in sections:
        all_real(_ints(args.kf_runs) if args.kf_runs else [], _ints(args.rp_runs) if args.rp_runs else [], args.pose)
    if "offset" in sections:
        offset_over_time(args.offset_run)
    if "broad" in sections:
        broad(args.trials, args.broad_methods.split(","))
    if "future-cut" in sections:
        future_cut()
    if "live" in sections:
        live_figures(args.live_s)


if __name__ == "__main__":
    main()
