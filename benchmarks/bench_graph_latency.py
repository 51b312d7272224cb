"""Latency of the online graph modes: the per-update cost (median, p99) of fg-isam2 and
fg-fixed-lag against the time budget one update has (``update_every`` keyframe periods), and VQF's
per-sample update measured in the same process as the peer.

    python benchmarks/bench_graph_latency.py                       # BROAD 21 (first 60 s), sim:thesis
    python benchmarks/bench_graph_latency.py --trial 06 --seconds 0   # a whole trial

The per-update time is the solver's (``SmootherResult.info["update_ms"]``: GTSAM's update, the
estimates read back, one marginal covariance), wall clock, measured on a shared machine: read the
ratios, not the milliseconds. "keeps up" = p99 below the budget; a live board at 286 Hz with
5 samples per keyframe gives one update every 17.5 ms.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fgfusion.datapath import data_path
from fgfusion.graph import SmootherParams, smooth

DATA = data_path("broad")


def _vqf_per_sample_ms(seq, n: int = 20000) -> float:
    from vqf import VQF

    imu = seq.imu
    dt = float(np.median(np.diff(imu.t)))
    f = VQF(dt)
    m = min(n, len(imu))
    gyr, acc = np.ascontiguousarray(imu.gyr[:m]), np.ascontiguousarray(imu.acc[:m])
    mag = None if imu.mag is None else np.ascontiguousarray(imu.mag[:m])
    times = np.empty(m)
    for i in range(m):
        t0 = time.perf_counter()
        if mag is None:
            f.update(gyr[i], acc[i])
        else:
            f.update(gyr[i], acc[i], mag[i])
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e3)


def _row(name, seq, params, mode):
    r = smooth(seq, params, mode)
    um = np.asarray(r.info["update_ms"])
    dt_kf = float(np.median(np.diff(r.keyframe_t)))
    budget = dt_kf * int(r.info["update_every"]) * 1e3
    med, p99 = float(np.median(um)), float(np.percentile(um, 99))
    print(f"{name:34s} {len(um):7d} {med:9.2f} {p99:9.2f} {budget:9.1f} {p99 / budget:7.2f} "
          f"{'yes' if p99 < budget else 'no':>5s}")
    return med


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--trial", default="21")
    ap.add_argument("--seconds", type=float, default=60.0, help="first seconds of the trial (0: all)")
    ap.add_argument("--no-sim", action="store_true", help="BROAD only")
    args = ap.parse_args(argv)
    seqs = []
    if not Path(args.data).exists():
        print(f"BROAD not found at {args.data}: skipped (--data DIR)")
    else:
        from fgfusion.io import broad

        s = broad.load(args.data, trials=args.trial)[0]
        if args.seconds:
            n = int(np.searchsorted(s.imu.t, s.imu.t[0] + args.seconds))
            from fgfusion.types import Sequence

            s = Sequence(s.imu.slice(0, n), s.name, s.nav_frame, None, None, s.meta)
        seqs.append(s)
    from fgfusion.sim.thesis import simulate_thesis

    if not args.no_sim:
        seqs.append(simulate_thesis(0))
    print(f"{'run':34s} {'updates':>7s} {'med ms':>9s} {'p99 ms':>9s} {'budget':>9s} {'p99/bud':>7s} {'keeps':>5s}")
    for seq in seqs:
        peer = _vqf_per_sample_ms(seq)
        print(f"-- {seq.name} ({seq.imu.t[-1] - seq.imu.t[0]:.0f} s, VQF per sample {peer * 1e3:.1f} µs)")
        for mode, kw in (("isam2", {}), ("fixed_lag", {"update_every": 1}), ("fixed_lag", {})):
            label = f"fg-{mode.replace('_', '-')}" + "".join(f" {k}={v}" for k, v in kw.items())
            med = _row(label, seq, SmootherParams(covariance=True, **kw), mode)
            print(f"{'':34s} median update = {med / peer:.0f}x VQF's per-sample update")


if __name__ == "__main__":
    main()
