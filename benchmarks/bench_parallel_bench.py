"""``fgfusion bench`` on the engine: serial vs ``--workers 1`` vs ``--workers 2``, rows and wall times.

    python benchmarks/bench_parallel_bench.py [--trials 02+07+21+32] [--methods madgwick,mahony,vqf,ahrs-ekf,fg-batch]
        [--repeat 3] [--data DIR (default: <data root>/broad)]

One process: the serial bench (``bench.run_bench`` on sequences loaded here) and the engine with a
local cluster of 1 and 2 workers, alternated ``--repeat`` times; median wall times (cluster start
and the workers' first imports/compilation included, start printed separately) and whether every
row equals the serial one outside the timing fields. The machine is shared: read the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from fgfusion import bench, estimators
from fgfusion.datapath import data_path
from fgfusion.parallel import Engine, bench_parallel

DATA = data_path("broad")
TIMING = {"runtime_s", "samples_per_s", "setup_s"}


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--trials", default="02+07+21+32")
    ap.add_argument("--methods", default="madgwick,mahony,vqf,ahrs-ekf,fg-batch")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    specs = [f"broad:{args.data}:trials={args.trials}"]
    methods = estimators.parse_method_list(args.methods)
    walls: dict[str, list[float]] = {"serial": [], "workers 1": [], "workers 2": []}
    starts: dict[int, list[float]] = {1: [], 2: []}
    equal = True
    reference = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        serial = bench.run_bench(bench.load_sequences(specs), methods, progress=False)
        walls["serial"].append(time.perf_counter() - t0)
        reference = reference or _strip(serial.rows)
        equal &= _strip(serial.rows) == reference
        for w in (1, 2):
            t0 = time.perf_counter()
            with Engine(workers=w):
                starts[w].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            res = bench_parallel(specs, methods, workers=w, progress=False)
            walls[f"workers {w}"].append(time.perf_counter() - t0)
            equal &= _strip(res.rows) == reference
    n = len(reference)
    print(f"bench {args.methods} on BROAD {args.trials}: {n} rows, {args.repeat} alternated repeats "
          f"(median wall s; loading and the cluster's start included)")
    for k, v in walls.items():
        extra = f"; cluster start {statistics.median(starts[int(k[-1])]):.1f} s" if k.startswith("workers") else ""
        print(f"  {k:9s}: {statistics.median(v):6.1f} s  (all: {', '.join(f'{x:.1f}' for x in v)}{extra})")
    m = {k: statistics.median(v) for k, v in walls.items()}
    print(f"speed-up workers 2 vs workers 1: {m['workers 1'] / m['workers 2']:.2f}x; vs serial: "
          f"{m['serial'] / m['workers 2']:.2f}x")
    print(f"every row equal to the serial run (timing fields aside): {equal}")


if __name__ == "__main__":
    main()
