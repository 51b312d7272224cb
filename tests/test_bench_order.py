"""Nothing a method returns depends on which methods ran before it: the same bench with the methods
in reverse order gives identical rows (the shared SLAM preparation is content-keyed and owned by
the run, its results read-only, each caller's Alignment its own deep copy)."""

import numpy as np

from fgfusion import bench
from fgfusion.sim.thesis import simulate_thesis

# the thesis's filters, every fusion model and the SLAM stream (one shared preparation), a peer
METHODS = ["ahrs-ekf", "slam", "fuse-augmented", "fuse-mmse", "fuse-t2t", "fuse-t2t-exact", "fuse-convex",
           "fuse-mtf", "madgwick", "vqf"]
TIMING = {"runtime_s", "samples_per_s", "setup_s", "setup_paid_by"}


def _by_method(rows):
    return {r["method"]: {k: v for k, v in r.items() if k not in TIMING} for r in rows}


def _same(a, b, where):
    assert a.keys() == b.keys(), where
    for k in a:
        va, vb = a[k], b[k]
        if isinstance(va, float) and isinstance(vb, float) and np.isnan(va) and np.isnan(vb):
            continue
        assert va == vb, f"{where}: {k}: {va!r} != {vb!r}"


def test_the_bench_in_reverse_order_gives_identical_rows():
    seq = simulate_thesis(1, duration_s=60.0)
    fwd = bench.run_bench([seq], METHODS, progress=False, keep_tracks=True)
    rev = bench.run_bench([seq], METHODS[::-1], progress=False, keep_tracks=True)
    assert [r["method"] for r in rev.rows] == METHODS[::-1]
    a, b = _by_method(fwd.rows), _by_method(rev.rows)
    assert all(a[m]["error"] is None for m in METHODS), {m: a[m]["error"] for m in METHODS}
    for m in METHODS:
        _same(a[m], b[m], m)
        ta, tb = fwd.tracks[seq.name][m], rev.tracks[seq.name][m]
        np.testing.assert_array_equal(ta.quat_wxyz, tb.quat_wxyz, err_msg=m)
        if ta.cov is not None:
            np.testing.assert_array_equal(ta.cov, tb.cov, err_msg=m)
