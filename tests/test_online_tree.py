"""The shape of the online solvers' Bayes tree: what an update costs follows from it (no timings
here; benchmarks/bench_speed.py measures them)."""

from __future__ import annotations

import gtsam
import numpy as np

from fgfusion import datasets
from fgfusion.graph import SmootherParams, online
from fgfusion.graph.problem import Problem


def test_the_slams_backlog_joining_isam2_keeps_the_tree_sparse(monkeypatch):
    """When the SLAM joins iSAM2 (A and C with the factors of every pose so far), iSAM2's default
    ordering put every key of the new factors last: ~540 keyframes in one dense root clique
    (1.37 M non-zeros on sim:thesis, 2100 per keyframe; that update and the marginal after it took
    9 s of the run's 9.7). Failed on 91ca020..d42a595; now the tree stays ~75 non-zeros per keyframe."""
    seq = datasets.load("sim:thesis")[0]
    prob = Problem(seq, SmootherParams().resolved(seq), lookahead_s=0.0)
    nnz = []
    base = gtsam.ISAM2

    class Counting(base):
        def update(self, *args, **kwargs):
            res = base.update(self, *args, **kwargs)
            nnz.append(self.treeNnz())
            return res

    monkeypatch.setattr(online.gtsam, "ISAM2", Counting)
    out = online._online(prob, "isam2", {})
    assert out["use_slam"]  # the SLAM did join
    assert nnz and max(nnz) < 150 * prob.n_kf, (max(nnz), int(np.argmax(nnz)))
