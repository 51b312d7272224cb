"""The batch smoother's marginals in one pass along the chain (graph/marginals.py) against
independent computations: the dense inverse of the information matrix (numpy) on a random chain,
and GTSAM's per-key ``marginalCovariance`` on the Bayes tree on the smoother's own graphs (the
keyframe chain with bias keys, the SLAM drift chain, a constant bias and the iron variable as
the border)."""

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, X

from fgfusion import datasets, estimators
from fgfusion.graph import batch
from fgfusion.graph.batch import _batch, _marginals_bayes_tree
from fgfusion.graph.builder import KEY_A, KEY_C
from fgfusion.graph.marginals import chain_marginals
from fgfusion.graph.params import SmootherParams
from fgfusion.graph.problem import Problem
from fgfusion.sim.thesis import simulate_thesis

REL = 1e-9


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _random_chain(n=40, seg=5, border_dim=4, seed=0):
    """Keyframe-like keys (3) in a chain, a bias-like key (3) per ``seg`` keys on ternary factors,
    and one key of ``border_dim`` touching every keyframe (as the iron variable does)."""
    rng = np.random.default_rng(seed)
    g = gtsam.GaussianFactorGraph()
    unit = gtsam.noiseModel.Unit
    far = gtsam.symbol("z", 0)
    v = gtsam.Values()
    for k in range(n):
        v.insert(X(k), np.zeros(3))
    for j in range(n // seg + 1):
        v.insert(B(j), np.zeros(3))
    v.insert(far, np.zeros(border_dim))
    g.add(X(0), rng.normal(size=(3, 3)) + 3 * np.eye(3), rng.normal(size=3), unit.Create(3))
    g.add(B(0), np.eye(3), np.zeros(3), unit.Create(3))
    for k in range(n - 1):
        g.add(X(k), rng.normal(size=(3, 3)), X(k + 1), rng.normal(size=(3, 3)), B(k // seg), rng.normal(size=(3, 3)),
              rng.normal(size=3), unit.Create(3))
    for j in range(n // seg):
        g.add(B(j), np.eye(3), B(j + 1), -np.eye(3), np.zeros(3), unit.Create(3))
    for k in range(0, n, 2):
        g.add(X(k), rng.normal(size=(2, 3)), far, rng.normal(size=(2, border_dim)), rng.normal(size=2), unit.Create(2))
    g.add(far, np.eye(border_dim), np.zeros(border_dim), unit.Create(border_dim))
    return g, v, far


def test_chain_marginals_equal_the_dense_inverse_of_a_random_chain():
    g, v, far = _random_chain()
    A, _ = g.jacobian()  # columns: the keys in sorted order (b..., x..., z), each its dimension
    cov = np.linalg.inv(A.T @ A)
    keys = sorted(g.keys())
    off = np.concatenate([[0], np.cumsum([v.dims()[k] for k in keys])])
    got = chain_marginals(g, v, keys)
    assert got is not None
    for i, k in enumerate(keys):
        want = cov[off[i]:off[i + 1], off[i]:off[i + 1]]
        assert got[i].shape == want.shape
        assert _rel(got[i], want) < REL, gtsam.DefaultKeyFormatter(k)


def test_a_graph_that_is_no_chain_is_left_to_the_bayes_tree():
    """Random links between 200 keys (an expander, no chain: any ordering leaves blocks wider
    than allowed) -> None; the per-key elimination the smoother then takes equals GTSAM's own."""
    rng = np.random.default_rng(1)
    g = gtsam.GaussianFactorGraph()
    v = gtsam.Values()
    n = 200
    for k in range(n):
        v.insert(X(k), np.zeros(3))
        g.add(X(k), np.eye(3), np.zeros(3), gtsam.noiseModel.Unit.Create(3))
    for _ in range(3):
        for k in range(n):
            g.add(X(k), rng.normal(size=(3, 3)), X((k + 1 + rng.integers(n - 1)) % n), rng.normal(size=(3, 3)),
                  rng.normal(size=3), gtsam.noiseModel.Unit.Create(3))
    assert chain_marginals(g, v, [X(0)]) is None
    ref = _marginals_bayes_tree(g, [X(k) for k in range(10)])
    bt = g.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(g))
    assert all(_rel(r, bt.marginalCovariance(X(k))) < REL for k, r in enumerate(ref))


def _batch_graph(seq, **kw):
    p = replace(SmootherParams(**kw), mag_delay_s=0.0)
    prob = Problem(seq, p)
    out = _batch(prob, {})
    keys = [X(k) for k in range(prob.n_kf)] + [B(int(j)) for j in np.unique(prob.bias_of_kf)]
    if out["use_slam"]:
        keys += [KEY_A, KEY_C]
    return out, keys


@pytest.mark.parametrize("kw", [{}, {"bias_model": "constant"}, {"slam_drift_rad_per_sqrt_s": 0.0}],
                         ids=["drift-chain", "constant-bias", "constant-mount"])
def test_the_smoothers_marginals_equal_gtsams_per_key_marginals(kw):
    """sim:thesis with its SLAM stream: keyframes, 1 s bias keys, the A/C drift chain (1 s keys);
    a constant bias or a constant camera mount (one key on every SLAM factor) is the border."""
    seq = simulate_thesis(0, rest_s=4.0, segment_s=4.0)
    out, keys = _batch_graph(seq, **kw)
    assert out["use_slam"]
    g, v = out["graph"], out["values"]
    gfg = g.linearize(v)
    got = chain_marginals(gfg, v, keys)
    assert got is not None
    bt = gfg.eliminateMultifrontal(out["ordering"])
    worst = max(_rel(c, bt.marginalCovariance(k)) for c, k in zip(got, keys))
    assert worst < REL, worst


def test_the_iron_variables_marginal_through_the_smoother(monkeypatch):
    """fg-batch with the hard/soft iron estimated (its 9-vector touches every heading factor: the
    border): the keyframe covariances and the calibration's σ equal the per-key elimination's."""
    seq = datasets.load("sim:random", duration_s=30.0, mag_hard_iron_uT=(30.0, -12.0, 8.0))[0]
    run = dict(full=True, mag_calibration="on", use_slam=False)
    seen = []
    monkeypatch.setattr(batch, "chain_marginals", lambda *a: seen.append(chain_marginals(*a)) or seen[-1])
    chain = estimators.run("fg-batch", seq, **run)
    assert chain.info["mag_calibration"]["applied"] == "estimated"
    assert seen and seen[-1] is not None  # the chain's pass, the iron in its border
    monkeypatch.setattr(batch, "chain_marginals", lambda *a: None)
    tree = estimators.run("fg-batch", seq, **run)
    assert _rel(chain.keyframe_cov, tree.keyframe_cov) < REL
    assert _rel(chain.info["mag_calibration"]["cov"], tree.info["mag_calibration"]["cov"]) < REL
    assert _rel(chain.align_cov["gyro_bias_last"], tree.align_cov["gyro_bias_last"]) < REL
    assert np.array_equal(chain.track.quat_wxyz, tree.track.quat_wxyz)
