"""Throughput (IMU samples per second) and accuracy of each method on BROAD, in one process.

    python benchmarks/bench_peers_broad.py [--data DIR] [--trials 01+07+24]
        [--methods vqf,vqf-offline,madgwick,madgwick-ahrs,mahony,mahony-ahrs,fusion] [--repeat 3]

(default ``--data``: ``<data root>/broad``, the data root being $FGFUSION_DATA or ../shared/data)

Prints per method: the median samples/s over the trials (median over ``--repeat`` runs per trial),
the ratio to VQF measured in the same process (timings on a shared machine are noisy; ratios
less so), and the mean total / heading / inclination RMSE (deg) over the chosen trials with
BROAD's metric (movement phases, NaN truth left out). The slow pure-Python peers (the ``ahrs``
package) run on fewer samples with ``--max-samples``. Madgwick's numba loop is compiled once
before timing.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fgfusion import estimators, metrics
from fgfusion.datapath import data_path
from fgfusion.io import broad
from fgfusion.types import Sequence

DEFAULT_DATA = data_path("broad")
SLOW = {"madgwick-ahrs", "mahony-ahrs"}


def _head(seq: Sequence, n: int) -> Sequence:
    """The first ``n`` samples (for timing the slow peers only)."""
    imu = seq.imu.slice(0, n)
    return Sequence(imu, name=seq.name, nav_frame=seq.nav_frame, meta={})


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--trials", default=None, help="e.g. 01+07+24 (default: all)")
    ap.add_argument("--methods", default="vqf,vqf-offline,madgwick,madgwick-ahrs,mahony,mahony-ahrs,fusion")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--max-samples", type=int, default=5000,
                    help="samples timed for the slow pure-Python peers (ahrs package)")
    ap.add_argument("--accuracy", action="store_true", help="also score (full trials, slow peers too)")
    args = ap.parse_args(argv)

    seqs = broad.load(args.data, trials=args.trials)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    # compile / import everything before timing
    warm = _head(seqs[0], 500)
    for m in methods:
        estimators.run(m, warm)

    rate: dict[str, list[float]] = {m: [] for m in methods}
    errs: dict[str, list[tuple[float, float, float]]] = {m: [] for m in methods}
    for s in seqs:
        for m in methods:
            target = _head(s, args.max_samples) if m in SLOW else s
            times = []
            for _ in range(args.repeat if m not in SLOW else 1):
                t0 = time.perf_counter()
                tr = estimators.run(m, target)
                times.append(time.perf_counter() - t0)
            rate[m].append(len(target.imu) / statistics.median(times))
            if m in SLOW and args.accuracy:
                tr = estimators.run(m, s)
            if m not in SLOW or args.accuracy:
                sc = metrics.score(tr, s.truth, s.meta["score_mask"])
                errs[m].append((sc.total_rmse_deg, sc.heading_rmse_deg, sc.inclination_rmse_deg))

    ref = statistics.median(rate["vqf"]) if "vqf" in rate else None
    print(f"BROAD: {len(seqs)} trial(s), {sum(len(s.imu) for s in seqs)} samples; "
          f"median over trials of samples/s (median of {args.repeat} runs)")
    print(f"{'method':<15} {'samples/s':>12} {'vs vqf':>8} {'total°':>8} {'head°':>8} {'incl°':>8}")
    for m in methods:
        r = statistics.median(rate[m])
        e = np.mean(errs[m], axis=0) if errs[m] else [float("nan")] * 3
        ratio = f"{r / ref:8.3f}" if ref else "       -"
        print(f"{m:<15} {r:12.0f} {ratio} {e[0]:8.3f} {e[1]:8.3f} {e[2]:8.3f}")


if __name__ == "__main__":
    main()
