"""The batch solver: Levenberg–Marquardt over the whole graph (non-causal), with the linearised
magnetometer and SLAM factors re-linearised in an outer loop — at every LM step while the point
converges fast, by whole LM passes once it crawls; marginals in one pass along the chain."""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from . import factors as fx
from .builder import GraphBuilder, _bias_per_kf, _rot_matrices, akey, ckey
from .marginals import chain_marginals
from .params import SmootherParams
from .problem import Problem

log = logging.getLogger(__name__)
IRON_EXTRA_OUTER = 5
# single Gauss-Newton steps, each re-linearising the linearised factors, until the point is
# estimated within STEP_TOL_RAD of the fixed point, or until a step is more than STEP_RATIO_MAX of
# the one before (then whole LM passes, as the outer loop had): on BROAD 02 / 11 two steps each
# instead of 5 / 7 LM iterations; the fast and disturbed trials (15, 21, 28) crawl under the
# robust kernels and go on with whole passes (the steps alone left 21 at +0.45 deg). 1e-3 rad
# (0.06 deg; 1e-4 until issue 32's third round): one step fewer on BROAD 11, the 22 trials within
# 0.015 deg of 1e-4's (mean 1.2705 -> 1.2697, NEES 1.9305 -> 1.9288), the keyframe runs 0.889 both
STEP_TOL_RAD = 1e-3
STEP_RATIO_MAX = 0.3
# COLAMD's elimination ordering up to this many variables (a fifth of where its deep Bayes tree
# overflowed the stack), METIS above (_ordering)
COLAMD_MAX_KEYS = 20_000


def _ordering(graph: gtsam.NonlinearFactorGraph, n_keys: int) -> gtsam.Ordering:
    """The elimination ordering: COLAMD up to ``COLAMD_MAX_KEYS`` variables, METIS above. On the
    attitude chain COLAMD's elimination is ~2x faster (BROAD 02, 2 051 keys: 13 vs 30 ms, an LM
    step 32 vs 60 ms), but its Bayes tree is as deep as the chain is long: GTSAM's recursion
    overflowed the stack near 100k states (docs/conventions.md, facts; a Rot3 chain: 50k fine,
    100k a segmentation fault), where METIS's nested dissection stays shallow."""
    if n_keys <= COLAMD_MAX_KEYS:
        return gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    return gtsam.Ordering.MetisNonlinearFactorGraph(graph)


def _gauss_newton_step(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                       ordering: gtsam.Ordering) -> tuple[gtsam.Values, gtsam.VectorValues] | None:
    """One Gauss–Newton step (linearise, solve, retract): (the new values, the step), or None
    where it raised the cost or the system is indeterminate: there the caller takes LM's damped
    step instead. The single steps' LM (one iteration from λ = 1e-5) took the same step (BROAD 02
    and 11: estimates within 2.4e-6°, angle_between's floor) for 1.4x the time: its damped system
    (a prior per variable) and its error passes (BROAD 02: 28 vs 20 ms a step)."""
    try:
        # sequential elimination (a Bayes net): the chain's cliques are a keyframe or two, and the
        # multifrontal Bayes tree's bookkeeping cost more than it saved (BROAD 02: 8.5 vs 11.5 ms a
        # solve; the same step to 1e-18)
        delta = graph.linearize(values).eliminateSequential(ordering).optimize()
    except RuntimeError:  # an indeterminate system (BROAD 26 at its first step): LM damps it
        return None
    new = values.retract(delta)
    if graph.error(new) > graph.error(values):
        return None
    return new, delta


def _lm_params(p: SmootherParams) -> gtsam.LevenbergMarquardtParams:
    lm = gtsam.LevenbergMarquardtParams()
    lm.setOrderingType("METIS")  # the default ordering crashed near 100k states (docs/conventions.md, facts)
    lm.setLinearSolverType("SEQUENTIAL_CHOLESKY")  # as the single steps (_gauss_newton_step)
    lm.setMaxIterations(int(p.lm_max_iterations))
    lm.setRelativeErrorTol(1e-7)
    lm.setAbsoluteErrorTol(1e-9)
    return lm


def _batch(prob: Problem, timings: dict, iron=None, start: gtsam.Values | None = None) -> dict:
    """``iron``: the hard/soft-iron variable and its regimes (graph/iron_joint.py), estimated with the
    attitudes; ``start``: initial values of the keyframes and biases (else the initial guess)."""
    p = prob.p
    t0 = time.perf_counter()
    gb = GraphBuilder(prob)  # the preintegration: part of the build
    R0 = prob.initial_guess()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    xkeys = (np.uint64(X(0)) + np.arange(prob.n_kf, dtype=np.uint64)).tolist()  # X(k): its index in the low bits
    if start is not None:
        R0 = _rot_matrices(start, xkeys)
    fx.insert_rot3s(values, xkeys, R0)
    for j in gb.bias_keys:
        values.insert(B(int(j)), prob.bias_rest if start is None else np.asarray(start.atPoint3(B(int(j)))))
    if iron is not None:  # its knots, their prior and random walk (graph/iron_joint.py)
        iron.insert(values, graph)
    for f in gb.ahrs_factors(np.arange(prob.n_kf - 1)):
        graph.add(f)
    for f in gb.gravity_factors(np.flatnonzero(prob.aiding)):
        graph.add(f)
    graph.add(gb.bias_prior(int(gb.bias_keys[0])))
    for j0, j1 in zip(gb.bias_keys[:-1], gb.bias_keys[1:]):
        graph.add(gb.bias_between(int(j0), int(j1)))
    A = C = None
    use_slam = prob.use_slam
    if use_slam:
        segment_A: dict = {}  # each re-initialisation segment's initial world rotation
        segment_tilt: dict = {}  # and its free fit's tilt from level
        A, C, ok = prob.handeye(R0, segments=segment_A, tilts=segment_tilt)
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
            fx.insert_rot3(values, akey(int(j)), segment_A.get(prob.drift_key_segment.get(int(j), 0), A))
        for m in np.unique(prob.slam_mount_key):
            fx.insert_rot3(values, ckey(int(m)), C)
        graph.add(gb.align_prior(akey(int(cks[0])), A))
        graph.add(gb.mount_prior(ckey(prob.drift_key_mount[int(cks[0])]), C))
        last_seg = None
        for j in cks:  # a gravity-aligned SLAM world: each segment's vertical (on its first key)
            seg = prob.drift_key_segment.get(int(j), 0)
            if seg != last_seg:
                f = gb.world_tilt_prior(akey(int(j)), segment_A.get(seg, A), segment_tilt.get(seg, np.inf))
                if f is not None:
                    graph.add(f)
            last_seg = seg
        for j0, j1 in zip(cks[:-1], cks[1:]):
            for f in gb.drift_between(int(j0), int(j1), segment_A.get(prob.drift_key_segment.get(int(j0), 0), A)):
                graph.add(f)
    timings["build_s"] = time.perf_counter() - t0

    lin_start = graph.size()
    kall = np.arange(prob.n_kf)
    sall = np.arange(len(prob.slam_t)) if use_slam else np.zeros(0, int)
    lm_pass = _lm_params(p)
    lm_step = _lm_params(p)
    lm_step.setMaxIterations(1)
    # single steps while the point converges fast; the iron path decides its regimes per whole pass
    single = iron is None
    t0 = time.perf_counter()
    iters, changes = [], []
    # the iron variable moves the heading of the whole graph: more re-linearisations to settle
    n_pass = max(1, int(p.n_outer)) + (IRON_EXTRA_OUTER if iron is not None else 0)
    whole = 0
    Rk = _rot_matrices(values, xkeys)
    for it in range(int(p.lm_max_iterations) + n_pass):
        lin = []
        if prob.use_mag and iron is None:
            ka = kall[prob.mag_aiding]
            # the rows of consecutive keyframes in pairs (half the factors to build, linearise and
            # eliminate; the iron path's split changes per pass, so one row per factor there)
            lin += gb.mag_factors(ka, Rk[ka], lin_values=values, pairs=True)
        elif prob.use_mag:  # the clean regime's heading factors, then the iron regime's
            theta = iron.theta_of(values)  # each keyframe's
            if it > 0:
                iron.decide(theta, Rk)
            ka = kall[prob.mag_aiding & ~iron.regime]
            ki = kall[prob.mag_aiding & iron.regime]
            lin += gb.mag_factors(ka, Rk[ka], lin_values=values) if len(ka) else []
            lin += iron.factors(ki, Rk[ki], theta, values) if len(ki) else []
        if use_slam:
            bias_k = _bias_per_kf(values, prob)
            prob.slam_dR_from_bias(bias_k)
            As = {int(j): values.atRot3(akey(int(j))).matrix() for j in np.unique(prob.slam_drift_key)}
            Cs = {int(m): values.atRot3(ckey(int(m))).matrix() for m in np.unique(prob.slam_mount_key)}
            lin += gb.slam_factors(sall, Rk[prob.slam_kf], As, Cs, lin_values=values)
        if it == 0:
            for f in lin:
                graph.add(f)
            # one fill-reducing ordering for every pass (the graph's structure stays)
            ordering = _ordering(graph, values.size())
            lm_pass.setOrdering(ordering)
            lm_step.setOrdering(ordering)
        else:
            for i, f in enumerate(lin):
                graph.replace(lin_start + i, f)
        step = _gauss_newton_step(graph, values, ordering) if single else None
        if step is None:  # a whole pass, or the step raised the cost: LM's damped step(s)
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_step if single else lm_pass)
            new = opt.optimize()
            iters.append(opt.iterations())
            Rn = _rot_matrices(new, xkeys)
        else:
            # the keyframes' new rotations from the step in numpy (X·Exp(δ), Rot3's retract; equal to
            # GTSAM's to round-off) instead of one Values read per keyframe
            new, delta = step
            iters.append(1)
            Rn = Rk @ rot.exp_matrix(np.asarray(delta.vector(xkeys)).reshape(-1, 3))
        change = max(np.max(rot.angle_between_matrices(Rk, Rn)), 0.0)
        changes.append(float(change))
        values, Rk = new, Rn
        if single:
            # one LM step per re-linearisation: converging as Newton's method does, the point is
            # within ~change·ρ/(1 − ρ) of the fixed point (ρ the ratio of the last two steps)
            if it >= 1:
                rho = change / max(changes[-2], 1e-300)
                if (rho < 1 and change * rho / (1 - rho) < STEP_TOL_RAD) or change < 1e-9:
                    break
                if rho > STEP_RATIO_MAX:  # the robust kernels' slow descent: whole LM passes from here
                    single = False
            continue
        whole += 1
        # the pass's linearisation point (this pass's start) and its optimum differ by ``change``:
        # below the tolerance, re-linearising there again moves the optimum by ~change² (measured on
        # BROAD 02: 0.08 / 1e-3 / 1e-4 rad over three passes)
        if change < max(float(p.outer_tol_rad), 1e-6) or whole >= n_pass:
            break
    timings["solve_s"] = time.perf_counter() - t0
    return {"values": values, "graph": graph, "ordering": ordering, "use_slam": use_slam, "heading_free": heading_free,
            "info": {"lm_iterations": iters, "outer": len(iters), "outer_change_rad": changes}}


def _marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys,
               ordering: gtsam.Ordering | None = None) -> list:
    """Marginal covariances of ``keys`` at ``values``: in one pass along the chain where the graph
    is one (graph/marginals.py: the keyframes, biases and SLAM drift keys in time, the far-reaching
    variables as a border; exact), else per key on the Bayes tree."""
    gfg = graph.linearize(values)
    covs = chain_marginals(gfg, values, keys)
    if covs is None:
        log.info("marginals: not a chain (or not positive definite); per key on the Bayes tree")
        covs = _marginals_bayes_tree(gfg, keys, ordering)
    return covs


def _marginals_bayes_tree(gfg: gtsam.GaussianFactorGraph, keys, ordering: gtsam.Ordering | None = None) -> list:
    """Marginal covariances from one multifrontal elimination (scales to 100k keys, where
    ``gtsam.Marginals`` crashed — docs/conventions.md, facts); ``ordering``: the solver's (the same
    graph's structure: COLAMD up to 20k variables, METIS above), else METIS computed here."""
    if ordering is None:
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
