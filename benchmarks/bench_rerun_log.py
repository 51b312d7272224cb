"""Time to log a full BROAD trial for four methods to rerun (column sends) vs per-sample ``rr.log``.

    python benchmarks/bench_rerun_log.py [--trial FILE.hdf5] [--subset 1000] [--repeat 3]

Loads one BROAD trial (default: trial 02, ~53 k samples at 286 Hz), runs up to four registered
methods on it (those that are implemented in this checkout; the rest are filled with synthetic
tracks, truth ⊗ noise with a covariance, which log exactly the same entities), then times
``fgfusion.viz.rerun_bridge.log_run`` (median of ``--repeat``) against per-sample ``rr.log`` of the
same entities (body quaternion, three Euler angles, total error, covariance trace) on the first
``--subset`` samples of each method, extrapolated linearly to the whole trial. Both in this process.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fgfusion import datasets, estimators, metrics
from fgfusion import rotations as rot
from fgfusion.datapath import data_path
from fgfusion.types import ImuData, OrientationTrack, Sequence

TRIAL = str(data_path("broad", "02_undisturbed_slow_rotation_B.hdf5"))
CANDIDATES = ["madgwick", "vqf", "ahrs-ekf", "mahony", "fusion", "vqf-offline"]


def load_trial(path: str) -> tuple[Sequence, str]:
    try:
        return datasets.load(f"broad:{path}")[0], f"BROAD {Path(path).name}"
    except Exception as exc:  # noqa: BLE001 - fall back to a synthetic trial of the same size
        n, rate = 53240, 286.0
        t = np.arange(n) / rate
        q = rot.from_euler_zyx(0.6 * np.sin(0.3 * t), 0.4 * np.sin(0.2 * t), 2.5 * np.sin(0.05 * t))
        seq = Sequence(ImuData(t, np.zeros((n, 3)), np.tile([0, 0, 9.81], (n, 1))), "synthetic", "ENU",
                       truth=OrientationTrack(t, q, frame="ENU"))
        return seq, f"synthetic 53 k samples (BROAD not loadable: {exc})"


def make_tracks(seq: Sequence, want: int = 4) -> dict[str, OrientationTrack]:
    tracks: dict[str, OrientationTrack] = {}
    for name in CANDIDATES:
        if len(tracks) == want:
            break
        try:
            t0 = time.perf_counter()
            tracks[name] = estimators.run(name, seq)
            print(f"  ran {name:12s} {time.perf_counter() - t0:6.2f} s")
        except Exception as exc:  # noqa: BLE001
            print(f"  skip {name:11s} ({type(exc).__name__}: {str(exc)[:60]})")
    rng = np.random.default_rng(0)
    truth = seq.truth
    n = len(seq.imu)
    k = 0
    while len(tracks) < want:
        k += 1
        sigma = 0.01 * k
        q, _, _ = metrics.resample(truth, seq.imu.t)
        q = rot.mul(q, rot.exp(rng.normal(0, sigma, (n, 3))))
        cov = np.tile(np.eye(3) * sigma**2, (n, 1, 1))
        tracks[f"synthetic-{k}"] = OrientationTrack(seq.imu.t, q, cov=cov, frame=seq.nav_frame,
                                                    extras={"gyro_bias": rng.normal(0, 1e-3, (n, 3))})
    return tracks


def per_sample(path: str, seq: Sequence, tracks: dict[str, OrientationTrack], subset: int) -> tuple[float, int]:
    import rerun as rr

    rec = rr.RecordingStream("fgfusion-bench-per-sample")
    rec.save(path)
    logged = 0
    t0 = time.perf_counter()
    for name, tr in tracks.items():
        m = min(subset, len(tr))
        q, _, _ = metrics.resample(seq.truth, tr.t[:m])
        eul = np.degrees(rot.euler_zyx(tr.quat_wxyz[:m]))
        err = np.degrees(metrics.total_error(tr.quat_wxyz[:m], q))
        ct = None if tr.cov is None else np.trace(tr.cov[:m], axis1=1, axis2=2) / 4
        for i in range(m):
            rec.set_time("time", duration=float(tr.t[i]))
            rr.log(f"world/{name}/body", rr.Transform3D(quaternion=rot.wxyz_to_xyzw(tr.quat_wxyz[i])), recording=rec)
            for j, ang in enumerate(("roll", "pitch", "yaw")):
                rr.log(f"plots/euler/{ang}/{name}", rr.Scalars(eul[i, j]), recording=rec)
            rr.log(f"plots/error/{name}", rr.Scalars(err[i]), recording=rec)
            if ct is not None:
                rr.log(f"plots/cov_trace/{name}", rr.Scalars(ct[i]), recording=rec)
        logged += m
    rec.disconnect()
    return time.perf_counter() - t0, logged


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trial", default=TRIAL)
    ap.add_argument("--subset", type=int, default=1000, help="samples per method for per-sample rr.log")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    from fgfusion.viz.rerun_bridge import log_run

    seq, what = load_trial(args.trial)
    print(f"trial: {what}: {len(seq.imu)} samples, {seq.duration_s:.0f} s, frame {seq.nav_frame}")
    tracks = make_tracks(seq)
    total = sum(len(tr) for tr in tracks.values())
    with tempfile.TemporaryDirectory() as d:
        times = []
        for r in range(args.repeat):
            p = Path(d) / f"cols{r}.rrd"
            t0 = time.perf_counter()
            log_run(str(p), seq, tracks)
            times.append(time.perf_counter() - t0)
        size = p.stat().st_size
        t_cols = statistics.median(times)
        t_ps, logged = per_sample(str(Path(d) / "ps.rrd"), seq, tracks, args.subset)
    per_sample_full = t_ps / logged * total
    print(f"methods: {', '.join(tracks)}  ({total} method samples + truth {len(seq.truth)})")
    print(f"log_run (columns, everything incl. NEES/bias/blueprint): median {t_cols:.3f} s over "
          f"{args.repeat} runs ({', '.join(f'{t:.3f}' for t in times)}), file {size / 1e6:.1f} MB")
    print(f"per-sample rr.log (body + Euler + error + cov only): {t_ps:.2f} s for {logged} samples "
          f"-> {per_sample_full:.1f} s extrapolated to {total}")
    print(f"ratio per-sample / columns: {per_sample_full / t_cols:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
