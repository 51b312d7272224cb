"""Speed of the factor-graph smoother: real-time factors against peers measured in the same
process, per-update costs over a 1-hour recording, and the batch solver's peak memory.

    python benchmarks/bench_graph_speed.py thesis            # sim:thesis, ~1 min
    python benchmarks/bench_graph_speed.py hour-fixed-lag    # 1 h at 100 Hz, keyframes at 50 Hz
    python benchmarks/bench_graph_speed.py hour-isam2 [--minutes 60]
    python benchmarks/bench_graph_speed.py hour-batch-memory # in a subprocess (peak RSS)
    python benchmarks/bench_graph_speed.py scale [--scale-minutes 10,30,60]   # 286 Hz + 20 Hz SLAM

Times are CPU seconds of this process (``time.process_time``; GTSAM's wheel is single-threaded),
so that the figures survive a shared machine; wall seconds are printed too. Real-time factor =
recording duration / CPU time. Each figure is the median of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from fgfusion import estimators
from fgfusion.graph import SmootherParams, smooth
from fgfusion.sim.thesis import simulate_thesis

HOUR_S = 3600.0


def _timed(fn, repeat: int):
    cpu, wall, out = [], [], None
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return float(np.median(cpu)), float(np.median(wall)), out


def thesis(args) -> None:
    seq = simulate_thesis(0)
    dur = seq.duration_s
    runs = {
        "fg-batch": lambda: smooth(seq, SmootherParams(), "batch"),
        "fg-isam2": lambda: smooth(seq, SmootherParams(), "isam2"),
        "fg-fixed-lag (10 Hz keyframes)": lambda: smooth(seq, SmootherParams(), "fixed_lag"),
        "fg-fixed-lag (50 Hz keyframes)": lambda: smooth(
            seq, SmootherParams(keyframe_every=1, update_every=50), "fixed_lag"),
        "ahrs-ekf (peer)": lambda: estimators.run("ahrs-ekf", seq),
        "vqf (peer)": lambda: estimators.run("vqf", seq),
    }
    estimators.run("ahrs-ekf", seq)  # warm-up (imports, caches)
    res = {}
    for name, fn in runs.items():
        cpu, wall, out = _timed(fn, args.repeat)
        res[name] = cpu
        extra = ""
        if hasattr(out, "info") and "update_ms" in out.info:
            um = out.info["update_ms"]
            extra = f"  per update: median {np.median(um):.2f} ms, p99 {np.percentile(um, 99):.2f} ms (wall)"
        print(f"{name:32s} cpu {cpu:6.3f} s  wall {wall:6.3f} s  real-time x{dur / cpu:7.1f}{extra}", flush=True)
    print(f"\nsim:thesis, {dur:.0f} s at {seq.imu.rate_hz:.0f} Hz; ratios of CPU time to the peers':")
    for name in runs:
        if "peer" in name:
            continue
        print(f"  {name:32s} {res[name] / res['ahrs-ekf (peer)']:6.2f}x ahrs-ekf   "
              f"{res[name] / res['vqf (peer)']:7.1f}x vqf")
    print("requirements: fg-batch >= 100x, fg-fixed-lag (50 Hz keyframes) >= 100x, fg-isam2 >= 20x real time")


def _blocks(um: np.ndarray, t: np.ndarray, block_s: float):
    rows = []
    for b0 in np.arange(0, t[-1] + 1e-9, block_s):
        sel = (t >= b0) & (t < b0 + block_s)
        if sel.any():
            u = um[sel]
            rows.append((b0, float(np.median(u)), float(np.percentile(u, 99)), int(sel.sum())))
    return rows


def hour_online(args, mode: str) -> None:
    dur = args.minutes * 60.0
    seq = simulate_thesis(0, duration_s=dur, rate_hz=100.0)
    peer_cpu, _, _ = _timed(lambda: estimators.run("ahrs-ekf", seq), 1)
    if mode == "fixed_lag":
        p = SmootherParams(keyframe_every=2, update_every=50)  # 50 Hz keyframes, 1 Hz updates
        label = "fg-fixed-lag, keyframes at 50 Hz, updates at 1 Hz, lag 3 s"
    else:
        p = SmootherParams(update_every=args.isam2_update_every)
        label = f"fg-isam2, keyframes at 20 Hz, update every {p.update_every} keyframe(s)"
    cpu, wall, r = _timed(lambda: smooth(seq, p, mode), 1)
    um = r.info["update_ms"]
    n_kf = len(r.keyframe_t)
    t_upd = r.keyframe_t[np.minimum(np.arange(1, len(um) + 1) * p.update_every, n_kf) - 1]
    print(f"{label}: {dur / 60:.0f} min at 100 Hz, {n_kf} keyframes, {len(um)} updates")
    print(f"cpu {cpu:.1f} s, wall {wall:.1f} s, real-time x{dur / cpu:.1f}; ahrs-ekf (peer) cpu {peer_cpu:.1f} s "
          f"-> {cpu / peer_cpu:.2f}x the peer")
    print("per-update wall time by 10-minute block (ms): start  median  p99  updates")
    rows = _blocks(um, t_upd, 600.0)
    for b0, med, p99, cnt in rows:
        print(f"  {b0 / 60:5.0f} min  {med:7.3f}  {p99:7.3f}  {cnt}")
    print(f"last block / first block median: {rows[-1][1] / rows[0][1]:.2f}")


def _batch_in_own_process(simulate_args: str) -> dict:
    """fg-batch with covariances on ``simulate_thesis(0, <simulate_args>)`` in a fresh process (so
    its peak RSS is its own): cpu_s, samples, slam, keyframes, timings, rss_after_sim_kb, peak_rss_kb."""
    code = (
        "import json, resource, time\n"
        "from fgfusion.sim.thesis import simulate_thesis\n"
        "from fgfusion.graph import SmootherParams, smooth\n"
        f"seq = simulate_thesis(0, {simulate_args})\n"
        "rss_sim = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "c0 = time.process_time()\n"
        "r = smooth(seq, SmootherParams(), 'batch')\n"
        "cpu = time.process_time() - c0\n"
        "print(json.dumps({'cpu_s': cpu, 'samples': len(seq.imu), 'slam': len(seq.slam or ()), "
        "'keyframes': len(r.keyframe_t), 'timings': r.timings, 'rss_after_sim_kb': rss_sim, "
        "'peak_rss_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def hour_batch_memory(args) -> None:
    d = _batch_in_own_process(f"duration_s={args.minutes * 60.0}, rate_hz=100.0")
    gb = d["peak_rss_kb"] / 1024**2
    print(f"fg-batch on {args.minutes:.0f} min at 100 Hz ({d['keyframes']} keyframes, covariances included): "
          f"cpu {d['cpu_s']:.1f} s (real-time x{args.minutes * 60 / d['cpu_s']:.0f}), "
          f"peak RSS {gb:.2f} GB (after simulating: {d['rss_after_sim_kb'] / 1024**2:.2f} GB); limit 4 GB")
    print("timings:", {k: round(v, 2) for k, v in d["timings"].items()})
    print("(this process's own peak RSS:", f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2:.2f} GB)")


def scale(args) -> None:
    """fg-batch with covariances on simulated recordings of growing length at BROAD's 286 Hz with
    a 20 Hz SLAM stream, each in its own process (peak RSS); linear cost means constant per sample."""
    rows = []
    for minutes in (float(m) for m in args.scale_minutes.split(",")):
        d = _batch_in_own_process(f"duration_s={minutes * 60.0}, rate_hz=286.0, slam_rate_hz=(20.0, 20.0)")
        rows.append((minutes, d))
        gb = d["peak_rss_kb"] / 1024**2
        print(f"{minutes:4.0f} min: {d['samples']} samples, {d['slam']} SLAM, {d['keyframes']} keyframes; "
              f"cpu {d['cpu_s']:6.1f} s ({1e6 * d['cpu_s'] / d['samples']:5.2f} µs/sample), peak RSS {gb:5.2f} GB "
              f"({d['peak_rss_kb'] / d['samples']:5.2f} kB/sample; {d['rss_after_sim_kb'] / 1024**2:.2f} GB "
              f"after simulating); stages {({k: round(v, 1) for k, v in d['timings'].items()})}", flush=True)
    if len(rows) > 1:
        (m0, a), (m1, b) = rows[0], rows[-1]
        print(f"per sample, {m1:.0f} min / {m0:.0f} min: time {b['cpu_s'] / b['samples'] / (a['cpu_s'] / a['samples']):.2f}, "
              f"peak RSS {b['peak_rss_kb'] / b['samples'] / (a['peak_rss_kb'] / a['samples']):.2f} (goal: within 1.2; "
              "60 min < 60 s and < 2 GB)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["thesis", "hour-fixed-lag", "hour-isam2", "hour-batch-memory", "scale"])
    ap.add_argument("--scale-minutes", default="10,30,60")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--isam2-update-every", type=int, default=1)
    args = ap.parse_args()
    if args.what == "thesis":
        thesis(args)
    elif args.what == "hour-fixed-lag":
        hour_online(args, "fixed_lag")
    elif args.what == "hour-isam2":
        hour_online(args, "isam2")
    elif args.what == "scale":
        scale(args)
    else:
        hour_batch_memory(args)


if __name__ == "__main__":
    main()
