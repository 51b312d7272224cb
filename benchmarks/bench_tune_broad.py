"""BROAD's own grids reproduced with ``fgfusion tune``, and the engine's scaling on the Mahony grid.

    python benchmarks/bench_tune_broad.py [--method madgwick|mahony|both] [--workers 2]
        [--store DIR] [--scaling] [--data DIR (default: <data root>/broad)]

* Reproduction: every grid point of BROAD's example code (Madgwick β = 0.01…0.30 step 0.01: 30
  points; Mahony Kp = 0.02…2 step 0.02 × Ki = 0…0.004 step 0.0001: 4100 points) on every
  trial here (22 of BROAD's 39), compared with ``reference_results/results_<method>.mat``: the
  worst absolute difference over all (trial, point, angle) cells and the TAGP of the reference
  restricted to the same trials next to ours. The full Mahony grid is 90 200 runs. With
  ``--store DIR`` the rows go to ``DIR/<method>.jsonl`` and a rerun resumes.
* ``--trials``: a subset of the trials (the reference restricted to them likewise).
* ``--scaling``: a slice of the Mahony grid (20 Kp × 11 Ki on four trials: 880 runs) with
  ``--workers 1`` and ``--workers 2``, alternated three times in this process; medians of the
  wall times (cluster start included, printed separately). The machine is shared: read the
  ratio, not the seconds.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from fgfusion import tune
from fgfusion.datapath import data_path

DATA = data_path("broad")
GRIDS = {"madgwick": "beta=0.01:0.30:0.01", "mahony": "k_p=0.02:2:0.02,k_i=0:0.004:0.0001"}
SLICE = "k_p=0.02:0.4:0.02,k_i=0:0.004:0.0004"


def _spec(data: Path, trials: str | None) -> str:
    return f"broad:{data}" + (f":trials={trials}" if trials else "")


def reproduce(method: str, data: Path, workers: int, store: Path | None, trials: str | None) -> None:
    t0 = time.perf_counter()
    res = tune.tune(method, [_spec(data, trials)], tune.parse_grid(GRIDS[method]), workers=workers,
                    store=None if store is None else str(store / f"{method}.jsonl"), resume=store is not None)
    wall = time.perf_counter() - t0
    comp = tune.compare_reference(res, data / "reference_results" / f"results_{method}.mat")
    n = len(res.points) * len(res.sequences)
    print(f"\n== {method}: {len(res.points)} points x {len(res.sequences)} trials = {n} runs, "
          f"workers={workers}, wall {wall:.1f} s ({res.meta['resumed_rows']} rows resumed from the store)")
    print(tune.format_comparison(comp))
    t = res.tagp()
    print(f"our TAGP over the {len(res.sequences)} trials: {t['params']} mean total {t['mean_total_rmse_deg']:.3f}° "
          f"(heading {t['mean_heading_rmse_deg']:.3f}°, inclination {t['mean_inclination_rmse_deg']:.3f}°)")
    if res.errors:
        print(f"{len(res.errors)} failed runs, e.g. {res.errors[0]}")


def scaling(data: Path, trials: str, repeat: int = 3) -> None:
    from fgfusion.parallel import Engine

    grid = tune.parse_grid(SLICE)
    walls: dict[int, list[float]] = {1: [], 2: []}
    starts: dict[int, list[float]] = {1: [], 2: []}
    rows: dict[int, list] = {}
    for _ in range(repeat):
        for w in (1, 2):
            t0 = time.perf_counter()
            with Engine(workers=w):
                starts[w].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = tune.tune("mahony", [_spec(data, trials)], grid, workers=w, progress=False)
            walls[w].append(time.perf_counter() - t0)
            rows[w] = [(r["sequence"], r["params"], r["total_rmse_deg"]) for r in res.rows]
    n = len(rows[1])
    m1, m2 = statistics.median(walls[1]), statistics.median(walls[2])
    print(f"\n== scaling: mahony slice {SLICE}, {n} runs, {repeat} alternated repeats (median wall s, "
          f"cluster start included)")
    print(f"workers 1: {m1:.1f} s  (all: {', '.join(f'{x:.1f}' for x in walls[1])}; start {statistics.median(starts[1]):.1f} s)")
    print(f"workers 2: {m2:.1f} s  (all: {', '.join(f'{x:.1f}' for x in walls[2])}; start {statistics.median(starts[2]):.1f} s)")
    print(f"speed-up 2 vs 1: {m1 / m2:.2f}x; rows identical: {rows[1] == rows[2]}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--method", choices=["madgwick", "mahony", "both"], default="both")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", type=Path, help="folder for the results stores (resumable)")
    ap.add_argument("--scaling", action="store_true", help="only the workers 1 vs 2 timing on a slice")
    ap.add_argument("--trials", help="a subset of the trials (e.g. 01+07+15+26+28+32); default: all "
                                     "(with --scaling: 02+07+21+32)")
    args = ap.parse_args(argv)
    if args.scaling:
        scaling(args.data, args.trials or "02+07+21+32")
        return
    for m in (["madgwick", "mahony"] if args.method == "both" else [args.method]):
        reproduce(m, args.data, args.workers, args.store, args.trials)


if __name__ == "__main__":
    main()
