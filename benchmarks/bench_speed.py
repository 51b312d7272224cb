"""Throughput of every estimator as ratios to the peers, measured in one process on the same data
(issue 12's figures).

    python benchmarks/bench_speed.py                       # BROAD 02 and 11, sim:thesis, ~5-10 min
    python benchmarks/bench_speed.py --trials 02,11,26 --repeat 5
    python benchmarks/bench_speed.py --skip-online         # without fg-isam2 / fg-fixed-lag
    python benchmarks/bench_speed.py --methods vqf,vqf-offline,fg-batch --skip-fusion   # one lever, quickly
    python benchmarks/bench_speed.py --methods vqf,fg-isam2,fg-fixed-lag --skip-fusion  # the online modes (BROAD, sim:thesis)
    python benchmarks/bench_speed.py --methods vqf,fg-isam2,fg-fixed-lag --skip-fusion --skip-broad  # with SLAM only

Protocol: the thesis filters' compiled kernels are loaded (or built: a source tree without
``pip install``) once, first, and printed as their own line with the rows that share them. Each
method then pays its remaining one-time setup (imports: the registry's ``Entry.run_setup``,
``setup s``), one cold run (``cold s``, CPU: its caches empty, its preparation included), then
``--repeat`` warm runs, each timed on this process's CPU clock (``time.process_time``: the
shared machine's wall clock counts other jobs; GTSAM's wheel and the kernels are
single-threaded) and the median kept (``cpu s``).
samples/s = IMU samples / median CPU s; real-time factor = recording duration / median CPU s;
ratios against ``vqf`` (VQF's batch C++, ``updateBatch``) on the same sequences, fg-batch also
against ``vqf-offline``. BROAD has no SLAM stream, so the fusion models (and their peers vqf and
ahrs-ekf) run on the simulated thesis experiment, in one cache the bench owns (as ``fgfusion
bench`` does): the SLAM preparation (the AHRS pass, hand-eye, world fit, clock offset, failure
check) is paid once per sequence and shared by ``slam`` and every ``fuse-*`` row; its own line
says what it costs (cold, median of ``--repeat``) against the ahrs-ekf row. A fuse-* row's cold
run starts from an empty cache (what running that one method costs); its warm runs reuse the
preparation (the model itself, per sample, once prepared). The online smoothers print their
per-update latency (wall ms, median and p99, from ``SmootherResult.info``), also on sim:thesis
with its SLAM stream (their own table, against vqf there; in a cache the bench owns, as the
fusion table: the cold run from an empty cache, the warm runs with the SLAM preparation fg-isam2
and fg-fixed-lag share, that preparation its own line and each row's rate with it paid again), and the smoothers
their per-stage breakdown (``SmootherResult.timings``: prepare, build, solve, covariance, output;
wall s summed over the sequences, medians over the runs). Nothing here is a test: no thresholds fail.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgfusion import datasets, estimators
from fgfusion.datapath import data_path
from fgfusion.fingerprints import ContentCache

BROAD_DIR = data_path("broad")
FAST = ["vqf", "vqf-offline", "ahrs-ekf", "ahrs-ekf-robust", "madgwick", "fg-batch"]
ONLINE = ["fg-fixed-lag", "fg-isam2"]
GRAPH = ("fg-batch", *ONLINE)
STAGES = ("prepare_s", "build_s", "solve_s", "covariance_s", "output_s")
FUSION = ["vqf", "ahrs-ekf", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact",
          "fuse-convex", "fuse-mtf"]


def _broad(trials: list[str]):
    files = sorted(p for p in BROAD_DIR.iterdir() if p.name[:2] in trials and p.suffix in (".hdf5", ".mat"))
    seqs = []
    for f in files:
        seqs.extend(datasets.load(f"broad:{f}"))
    return seqs


def measure(name: str, seqs, repeat: int, cache: ContentCache | None = None) -> dict:
    """Setup (s), the cold run's CPU s (``cache`` emptied first), median warm CPU s over the
    sequences, samples, duration, update latencies."""
    t0 = time.perf_counter()
    estimators.METHODS[name].run_setup()
    setup = time.perf_counter() - t0
    if cache is not None:
        cache.clear()
    c0 = time.process_time()
    for s in seqs:  # the cold run (its preparation included); it warms the caches
        track = estimators.run(name, s, cache=cache)
    cold = time.process_time() - c0
    cpu = []
    lat = []
    stages = []
    for _ in range(repeat):
        c0 = time.process_time()
        st: dict = {}
        for s in seqs:
            if name in GRAPH:
                res = estimators.run(name, s, full=True, cache=cache)
                lat.append(np.asarray(res.info.get("update_ms", []), dtype=float))
                tm = dict(res.timings)
                if "online_s" in tm:  # the online modes build and solve keyframe by keyframe
                    tm["build_s"] = tm.get("online_build_s", 0.0)
                    tm["solve_s"] = tm["online_s"] - tm["build_s"]
                for k in STAGES:
                    st[k] = st.get(k, 0.0) + float(tm.get(k, 0.0))
            else:
                estimators.run(name, s, cache=cache)
        cpu.append(time.process_time() - c0)
        stages.append(st)
    n = sum(len(s.imu) for s in seqs)
    dur = sum(float(s.imu.t[-1] - s.imu.t[0]) for s in seqs)
    out = {"setup_s": setup, "cold_s": cold, "cpu_s": float(np.median(cpu)), "samples": n, "duration_s": dur,
           "backend": track.backend}
    if stages and stages[0]:
        out["stages"] = {k: float(np.median([st[k] for st in stages])) for k in STAGES}
    if any(u.size for u in lat):
        um = np.concatenate(lat)
        out["update_ms_median"] = float(np.median(um)) if um.size else float("nan")
        out["update_ms_p99"] = float(np.percentile(um, 99)) if um.size else float("nan")
    return out


def slam_preparation(seqs, repeat: int) -> float:
    """Median CPU s of the fusion models' shared preparation over the sequences, from an empty
    cache each time (:func:`fgfusion.methods.fusion.prepare`: what a fuse-* row's cold run pays
    on top of its model)."""
    from fgfusion.methods import fusion as mf
    cpu = []
    for _ in range(repeat):
        c0 = time.process_time()
        for s in seqs:
            mf.prepare(s, cache=ContentCache())
        cpu.append(time.process_time() - c0)
    return float(np.median(cpu))


def online_slam_preparation(seqs, repeat: int) -> float:
    """Median CPU s of the online modes' shared SLAM preparation over the sequences, from an empty
    cache each time (``Problem``'s causal one: the gyro's dead reckoning, the hand-eye, the
    provisional mount, the running clock offset, the failure check — what fg-isam2 and
    fg-fixed-lag's cold runs pay and their warm runs with the bench's cache reuse)."""
    from fgfusion.graph import SmootherParams, smoother
    from fgfusion.graph.problem import Problem
    cpu = []
    for _ in range(repeat):
        c = 0.0
        for s in seqs:
            params, look, _ = smoother.mode_params(s, SmootherParams(), "isam2")
            c += Problem(s, params, lookahead_s=look, cache=ContentCache()).slam_preparation_cpu_s
        cpu.append(c)
    return float(np.median(cpu))


def load_kernels() -> None:
    """The compiled kernels loaded (or built) now, timed, and printed once with the rows that share them."""
    from kalman_baseline import kernels
    t0 = time.perf_counter()
    lib = kernels.library()
    took = time.perf_counter() - t0
    users = [e.name for e in estimators.METHODS.values() if (e.setup or "").startswith("kalman_baseline.kernels:")]
    print(f"thesis filters: {lib.describe()}; loaded in {took:.3f} s wall, once, shared by {', '.join(users)}")


def table(title: str, res: dict, base: str, extra_base: dict | None = None, extra_notes: dict | None = None) -> None:
    print(f"\n{title}")
    print(f"{'method':16s} {'backend':>15s} {'setup s':>8s} {'cold s':>8s} {'cpu s':>8s} {'samples/s':>10s} "
          f"{'x ' + base:>9s} {'x realtime':>10s}  notes")
    for name, r in res.items():
        rate = r["samples"] / r["cpu_s"]
        ratio = rate / (res[base]["samples"] / res[base]["cpu_s"])
        notes = []
        for other, goal in (extra_base or {}).get(name, []):
            o = res[other]
            notes.append(f"{rate / (o['samples'] / o['cpu_s']):.3f}x {other} (goal {goal})")
        notes += (extra_notes or {}).get(name, [])
        if "update_ms_median" in r:
            notes.append(f"per update {r['update_ms_median']:.2f} ms median, {r['update_ms_p99']:.2f} ms p99")
        print(f"{name:16s} {r['backend'] or '-':>15s} {r['setup_s']:8.2f} {r['cold_s']:8.3f} {r['cpu_s']:8.3f} "
              f"{rate:10.0f} {ratio:9.3f} "
              f"{r['duration_s'] / r['cpu_s']:10.1f}  {'; '.join(notes)}", flush=True)
    staged = {name: r["stages"] for name, r in res.items() if "stages" in r}
    if staged:
        print(f"\n{'stages (wall s)':16s} " + " ".join(f"{k[:-2]:>10s}" for k in STAGES) + f" {'sum':>8s}")
        for name, st in staged.items():
            print(f"{name:16s} " + " ".join(f"{st[k]:10.3f}" for k in STAGES) + f" {sum(st.values()):8.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", default="02,11", help="BROAD trial numbers, comma-separated")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--online-repeat", type=int, default=1)
    ap.add_argument("--skip-online", action="store_true")
    ap.add_argument("--skip-broad", action="store_true", help="without the BROAD table (the sim:thesis ones only)")
    ap.add_argument("--skip-fusion", action="store_true", help="without the sim:thesis fusion table")
    ap.add_argument("--methods", help="comma-separated subset of the BROAD methods (default: all)")
    args = ap.parse_args()
    load_kernels()

    chosen = args.methods.split(",") if args.methods else FAST + ONLINE
    if not args.skip_broad:
        seqs = _broad(args.trials.split(","))
        print(f"BROAD trials {args.trials}: {len(seqs)} sequences, {sum(len(s.imu) for s in seqs)} samples")
        res = {m: measure(m, seqs, args.repeat) for m in FAST if m in chosen}
        if not args.skip_online:
            res.update({m: measure(m, seqs, args.online_repeat) for m in ONLINE if m in chosen})
        table("BROAD (CPU time, medians; ratios of samples/s)", res, "vqf", {
            "ahrs-ekf": [("vqf", ">= 0.5, goal 1.0")], "ahrs-ekf-robust": [("vqf", ">= 0.3")],
            "fg-batch": [("vqf-offline", ">= 0.2, goal 0.5 (issue 32)")] if "vqf-offline" in res else [],
            "fg-fixed-lag": [("vqf", ">= 300x real time, goal 1000x (issue 32)")],
            "fg-isam2": [("vqf", ">= 300x real time, goal 1000x (issue 32)")]})
    if not args.skip_online and any(m in chosen for m in ONLINE):
        # the online modes with a SLAM stream (the hand-eye, its factors, the alignment keys), in one
        # ContentCache the bench owns (as fgfusion bench does): a cold run from an empty cache (its
        # SLAM preparation included), the warm runs with the preparation shared (fg-isam2 and
        # fg-fixed-lag prepare the stream alike); the preparation its own line, and each row's rate
        # with it paid again
        sim = datasets.load("sim:thesis")
        ocache = ContentCache()
        nrep = max(args.online_repeat, args.repeat)
        ores = {m: measure(m, sim, nrep, ocache if m in ONLINE else None) for m in ["vqf", *ONLINE]
                if m == "vqf" or m in chosen}
        oprep = online_slam_preparation(sim, nrep)
        n_sim = sum(len(s.imu) for s in sim)
        table("sim:thesis with SLAM (the online modes; CPU time, medians; cold: from an empty cache, warm: the "
              "SLAM preparation shared)", ores, "vqf", None,
              extra_notes={m: [f"{n_sim / (ores[m]['cpu_s'] + oprep) / 1e3:.1f} k samples/s with the SLAM "
                               "preparation paid again" + (" (goal >= 20 k samples/s)" if m == "fg-isam2" else "")]
                           for m in ores if m in ONLINE})
        shared = [m for m in ONLINE if m in ores]
        print(f"\nSLAM preparation (online, causal: dead reckoning, hand-eye, provisional mount, running clock "
              f"offset, failure check), paid once per sequence and shared by {', '.join(shared)}: {oprep:.4f} s CPU")
    if args.skip_fusion:
        return
    sim = datasets.load("sim:thesis")
    cache = ContentCache()  # the bench's, as fgfusion bench owns one per run
    fres = {m: measure(m, sim, args.repeat, cache if m.startswith("fuse-") else None) for m in FUSION}
    table("sim:thesis with SLAM (the fusion models; CPU time, medians; fuse-*: cold from an empty cache, "
          "warm with the preparation shared)", fres, "vqf",
          {m: [("vqf", ">= 0.3")] for m in FUSION if m.startswith("fuse-")})
    prep = slam_preparation(sim, args.repeat)
    shared = [m for m in estimators.METHODS if m == "slam" or m.startswith("fuse-")]
    print(f"\nSLAM preparation (AHRS pass, hand-eye, world fit, clock offset, failure check), paid once per "
          f"sequence and shared by {', '.join(shared)}: {prep:.4f} s CPU = "
          f"{prep / fres['ahrs-ekf']['cpu_s']:.1f}x the ahrs-ekf row (goal <= 10x, 3x)")


if __name__ == "__main__":
    main()
