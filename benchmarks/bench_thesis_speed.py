"""Speed of the thesis's Kalman baseline: samples/s of ``ahrs-ekf``, of each fusion method, of the
step-by-step ``AhrsEkf.predict/update`` and of the fusion loop alone, with ratios against VQF
(``vqf`` package, ``VQF.updateBatch`` through the registered ``vqf`` method) on the same data in
the same process. Each figure is the median of ``--repeat`` runs (after one warm-up run, which
also compiles or loads the numba code).

    python benchmarks/bench_thesis_speed.py                 # sim:thesis seed 0 (65 s, 3251 samples)
    python benchmarks/bench_thesis_speed.py --reference     # + the numpy reference paths (slow)

Ratio = method samples/s ÷ VQF samples/s (> 1: faster than VQF). The machine is shared: compare
the ratios, not the absolute figures.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fgfusion import estimators
from fgfusion.sim.thesis import simulate_thesis

FUSION = ["fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex", "fuse-mtf"]


def _median_s(fn, repeat: int) -> float:
    fn()  # warm-up (numba: compile or load from the cache)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _steps(params, gyr, dts, z, backend):
    from kalman_baseline.ahrs_ekf import AhrsEkf
    try:
        f = AhrsEkf(params, backend=backend)
    except TypeError:  # a version without backends
        f = AhrsEkf(params)

    def run():
        for k in range(len(z)):
            if k:
                f.predict(gyr[k - 1], dts[k - 1])
            f.update(z[k])
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--reference", action="store_true", help="also time the numpy reference paths")
    args = ap.parse_args()

    seq = simulate_thesis(args.seed)
    n = len(seq.imu)
    print(f"sim:thesis seed {args.seed}: {n} samples, {seq.imu.t[-1] - seq.imu.t[0]:.0f} s; "
          f"median of {args.repeat} runs")
    vqf_s = _median_s(lambda: estimators.run("vqf", seq), args.repeat)
    rows = [("vqf (peer)", vqf_s)]
    for m in ["ahrs-ekf"] + FUSION:
        rows.append((m, _median_s(lambda m=m: estimators.run(m, seq), args.repeat)))

    from fgfusion.methods import fusion as mf
    from kalman_baseline import fusion as kf
    prep = mf.prepare(seq)
    a = prep.ahrs_inputs
    gyr, dts, z, params = a["gyr_deg_s"], a["dt"], a["z"], a["params"]
    rows.append(("AhrsEkf.predict/update steps", _median_s(_steps(params, gyr, dts, z, "auto"), args.repeat)))
    backends = ["auto", "python"] if args.reference else ["auto"]
    for backend in backends:
        for model in ("augmented", "mmse", "t2t", "t2t-exact", "convex", "mtf"):
            def run(model=model, backend=backend):
                kw = {} if backend == "auto" else {"backend": backend}
                kf.run_fusion(model, gyr, dts, z, params, prep.slam, prep.schedule.index, **kw)
            rows.append((f"run_fusion {model} [{backend}]", _median_s(run, 1 if backend == "python" else args.repeat)))
    if args.reference:
        rows.append(("AhrsEkf.predict/update steps [python]",
                     _median_s(_steps(params, gyr, dts, z, "python"), 1)))

    print(f"{'what':42s} {'s':>8s} {'samples/s':>11s} {'÷ VQF':>7s}")
    for name, s in rows:
        print(f"{name:42s} {s:8.4f} {n / s:11.0f} {vqf_s / s:7.2f}")


if __name__ == "__main__":
    main()
