"""The batch solver: Levenberg–Marquardt over the whole graph (non-causal), with the linearised
magnetometer and SLAM factors re-linearised in an outer loop; marginals from one elimination."""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from . import factors as fx
from .builder import GraphBuilder, _bias_per_kf, _rot_matrices, akey, ckey
from .params import SmootherParams
from .problem import Problem

log = logging.getLogger(__name__)
IRON_EXTRA_OUTER = 5


def _lm_params(p: SmootherParams) -> gtsam.LevenbergMarquardtParams:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setOrderingType("METIS")  # the default ordering crashed near 100k states (docs/conventions.md, facts)
    lm.setMaxIterations(int(p.lm_max_iterations))
    lm.setRelativeErrorTol(1e-7)
    lm.setAbsoluteErrorTol(1e-9)
    return lm


def _batch(prob: Problem, timings: dict, iron=None, start: gtsam.Values | None = None) -> dict:
    """``iron``: the hard/soft-iron variable and its regimes (graph/iron.py), estimated with the
    attitudes; ``start``: initial values of the keyframes and biases (else the initial guess)."""
    p = prob.p
    gb = GraphBuilder(prob)
    t0 = time.perf_counter()
    R0 = prob.initial_guess()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    if start is not None:
        R0 = _rot_matrices(start, [X(k) for k in range(prob.n_kf)])
    for k in range(prob.n_kf):
        values.insert(X(k), fx.rot3(R0[k]))
    for j in gb.bias_keys:
        values.insert(B(int(j)), prob.bias_rest if start is None else np.asarray(start.atPoint3(B(int(j)))))
    if iron is not None:
        values.insert(iron.key, iron.theta0)
        graph.add(iron.prior())
    for k in range(prob.n_kf - 1):
        graph.add(gb.ahrs(k))
    for k in np.flatnonzero(prob.aiding):
        graph.add(gb.gravity(int(k)))
    graph.add(gb.bias_prior(int(gb.bias_keys[0])))
    for j0, j1 in zip(gb.bias_keys[:-1], gb.bias_keys[1:]):
        graph.add(gb.bias_between(int(j0), int(j1)))
    A = C = None
    use_slam = prob.use_slam
    if use_slam:
        segment_A: dict = {}  # each re-initialisation segment's initial world rotation
        A, C, ok = prob.handeye(R0, segments=segment_A)
        if not ok:
            log.warning("%s: fewer than 4 SLAM samples inside the IMU's span; SLAM factors dropped "
                        "(reported in the result)", prob.seq.name)
            use_slam = False
    heading_free = not prob.use_mag  # without a magnetometer the nav heading is a gauge freedom
    if heading_free:
        graph.add(gb.heading_prior(0, R0[0]))
    if use_slam:
        cks = np.unique(prob.slam_drift_key)
        for j in cks:
            values.insert(akey(int(j)), fx.rot3(segment_A.get(prob.drift_key_segment.get(int(j), 0), A)))
            values.insert(ckey(int(j)), fx.rot3(C))
        graph.add(gb.align_prior(akey(int(cks[0])), A))
        graph.add(gb.align_prior(ckey(int(cks[0])), C))
        for j0, j1 in zip(cks[:-1], cks[1:]):
            for f in gb.drift_between(int(j0), int(j1)):
                graph.add(f)
    timings["build_s"] = time.perf_counter() - t0

    lin_start = graph.size()
    kall = np.arange(prob.n_kf)
    sall = np.arange(len(prob.slam_t)) if use_slam else np.zeros(0, int)
    lm = _lm_params(p)
    t0 = time.perf_counter()
    iters, changes = [], []
    # the iron variable moves the heading of the whole graph: more re-linearisations to settle
    for it in range(max(1, int(p.n_outer)) + (IRON_EXTRA_OUTER if iron is not None else 0)):
        Rk = _rot_matrices(values, [X(int(k)) for k in kall])
        lin = []
        if prob.use_mag and iron is None:
            ka = kall[prob.mag_aiding]
            lin += gb.mag_factors(ka, Rk[ka], lin_values=values)
        elif prob.use_mag:  # the clean regime's heading factors, then the iron regime's
            theta = np.asarray(values.atVector(iron.key))
            if it > 0:
                iron.decide(theta)
            ka = kall[prob.mag_aiding & ~iron.regime]
            ki = kall[prob.mag_aiding & iron.regime]
            lin += gb.mag_factors(ka, Rk[ka], lin_values=values) if len(ka) else []
            lin += iron.factors(ki, Rk[ki], theta, values) if len(ki) else []
        if use_slam:
            bias_k = _bias_per_kf(values, prob)
            prob.slam_dR_from_bias(bias_k)
            segs = [int(j) for j in np.unique(prob.slam_drift_key)]
            As = {j: values.atRot3(akey(j)).matrix() for j in segs}
            Cs = {j: values.atRot3(ckey(j)).matrix() for j in segs}
            lin += gb.slam_factors(sall, Rk[prob.slam_kf], As, Cs, lin_values=values)
        if it == 0:
            for f in lin:
                graph.add(f)
        else:
            for i, f in enumerate(lin):
                graph.replace(lin_start + i, f)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        new = opt.optimize()
        iters.append(opt.iterations())
        change = max(np.max(rot.angle_between(rot.from_matrix(Rk), rot.from_matrix(
            _rot_matrices(new, [X(int(k)) for k in kall])))), 0.0)
        changes.append(float(change))
        values = new
        # the pass's linearisation point (this pass's start) and its optimum differ by ``change``:
        # below the tolerance, re-linearising there again moves the optimum by ~change² (measured on
        # BROAD 02: 0.08 / 1e-3 / 1e-4 rad over three passes)
        if change < max(float(p.outer_tol_rad), 1e-6):
            break
    timings["solve_s"] = time.perf_counter() - t0
    return {"values": values, "graph": graph, "use_slam": use_slam, "heading_free": heading_free,
            "info": {"lm_iterations": iters, "outer": len(iters), "outer_change_rad": changes}}


def _marginals_bayes_tree(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys) -> list:
    """Marginal covariances from one METIS-ordered multifrontal elimination (scales to 100k keys,
    where ``gtsam.Marginals`` crashed — docs/conventions.md, facts)."""
    gfg = graph.linearize(values)
    ordering = gtsam.Ordering.MetisGaussianFactorGraph(gfg)
    try:
        bt = gfg.eliminateMultifrontal(ordering)
    except RuntimeError:
        # Cholesky calls a nearly indeterminate system singular (e.g. a short SLAM stream turning
        # about one axis: the mount about it rests on its loose prior next to the stiff A links);
        # QR eliminates it (slower, same marginals where both work)
        log.info("marginals: Cholesky found the system near-indeterminate; eliminating by QR")
        bt = gfg.eliminateMultifrontal(ordering, gtsam.EliminateQR)
    return [bt.marginalCovariance(k) for k in keys]
