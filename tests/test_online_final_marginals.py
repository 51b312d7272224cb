"""The online modes' alignment covariances (``SmootherResult.align_cov``: the first drift segment's
A and C at the end of the run) are read from the finished solver when first asked for
(graph/online.FinalMarginals), not at the end of every run: the same matrices as read at once."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion import datasets, estimators
from fgfusion.graph import SmootherParams
from fgfusion.graph.builder import akey, ckey
from fgfusion.graph.online import FinalMarginals, _online
from fgfusion.graph.problem import Problem
from fgfusion.graph.smoother import mode_params


@pytest.fixture(scope="module")
def thesis():
    return datasets.load("sim:thesis")[0]


def test_alignment_covariances_read_late_are_the_ones_at_the_end(thesis):
    params, look, _ = mode_params(thesis, SmootherParams(), "isam2")
    out = _online(Problem(thesis, params, lookahead_s=look), "isam2", {})
    assert out["use_slam"]
    lazy = out["align_cov"]
    assert isinstance(lazy, FinalMarginals) and "not read yet" in repr(lazy)
    c0 = out["c_first"]
    now = {"q_nav_slam": out["solver"].marginalCovariance(akey(c0)),
           "q_imu_cam": out["solver"].marginalCovariance(ckey(c0))}
    assert sorted(lazy) == sorted(now) and len(lazy) == 2
    for name, cov in now.items():
        assert np.array_equal(lazy[name], cov)
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0


def test_smoother_result_reports_them(thesis):
    res = estimators.run("fg-isam2", thesis, full=True)
    sig = np.degrees(np.sqrt(np.diag(res.align_cov["q_nav_slam"])))
    assert "q_imu_cam" in res.align_cov and np.all((sig > 0) & (sig < 5.0))
    assert dict(estimators.run("fg-isam2", thesis, full=True, covariance=False).align_cov).keys() == {"q_nav_slam", "q_imu_cam"}


def test_a_kept_result_lets_the_solver_go_once_align_cov_is_read(thesis):
    """Until read, align_cov holds the finished iSAM2 solver (most of a kept result's memory, the
    SmootherResult docstring and docs/smoother.md say); read once, nothing references it any more
    and the covariances stay as read."""
    import gc
    import weakref

    res = estimators.run("fg-isam2", thesis, full=True)
    solver = weakref.ref(res.align_cov._solver)
    gc.collect()
    assert solver() is not None  # held by the result alone
    read = {name: cov.copy() for name, cov in res.align_cov.items()}
    gc.collect()
    assert solver() is None
    assert all(np.array_equal(res.align_cov[name], cov) for name, cov in read.items())
