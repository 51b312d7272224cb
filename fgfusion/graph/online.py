"""The online solvers: iSAM2 (a solve every ``update_every`` keyframes, each solved keyframe as
first solved and those between predicted with the gyro: causal) and the incremental fixed-lag
smoother (each keyframe once it leaves the lag window)."""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from ..rest import TIME_TOL_S, count_before, count_upto
from . import factors as fx
from .builder import FEW_MAG_FACTORS, GraphBuilder, _bias_per_kf, _rot_matrices, akey, ckey
from .iron_online import online_iron, to_nav_frame
from .params import at_camera_rate, median_pose_interval_s
from .problem import Problem

FIXED_LAG_UPDATE_S = 0.6  # fixed-lag: one solver update per this much of keyframes (update_every=None; below)
# the windowed modes without a magnetometer, an estimated mount, poses at a camera's rate: A's heading
# prior at its fit when the SLAM joins (rad; full-history iSAM2 moves X_0's gauge onto A instead).
# EuRoC V1_01 --pose unknown, chosen on camera run 1 and keyframe run 0 (0.01 / 0.02 / 0.05 rad; camera
# runs 2 and 4 held out): docs/smoother.md
WINDOWED_A_HEADING_SIGMA_RAD = 0.02


def _online(prob: Problem, mode: str, timings: dict) -> dict:
    """One keyframe at a time over a whole recording (:class:`OnlineGraph` fed once)."""
    graph = OnlineGraph(prob, mode, timings)
    graph.advance(prob, final=True)
    return graph.finish()


class OnlineGraph:
    """The online graph with a ``push``-style interface: :meth:`advance` takes a
    :class:`Problem` and adds its keyframes not yet in the graph (iSAM2: each recorded as it is
    added; fixed-lag: once it leaves the window), :meth:`finish` returns the result. The problem
    may be a longer one each call (live, ``fgfusion.device.live_graph``: the recording so far)
    whose keyframes already added are the same; ``final`` says the recording ends with it (its
    last keyframe's update is then done even when not due)."""

    def __init__(self, prob: Problem, mode: str, timings: dict | None = None):
        self.timings = {} if timings is None else timings
        self.prob = prob
        self.result: dict | None = None
        self._loop = _online_loop(prob, mode, self.timings)
        next(self._loop)  # the solver and the supervisors set up from the first problem
        self._state: dict = {"n_recorded": 0}

    @property
    def recorded(self) -> dict:
        """The records so far: ``rec_R`` (K, 3, 3), ``rec_b`` (K, 3), ``rec_cov`` (or None),
        ``update_ms``; keyframes 0 .. ``n_recorded`` − 1 hold their final record (iSAM2: every
        keyframe added; fixed-lag: those that left the window)."""
        return self._state

    def advance(self, prob: Problem, final: bool = False) -> int:
        """Add ``prob``'s keyframes not in the graph yet; returns ``n_recorded``."""
        if self.result is not None:
            raise RuntimeError("the online graph has finished (advance after final=True)")
        self.prob = prob
        try:
            self._state = self._loop.send((prob, final))
        except StopIteration as stop:
            self.result = stop.value
            self._state = {**self.result, "n_recorded": prob.n_kf, "update_ms": list(self.result["info"]["update_ms"]),
                           "update_every": self.result["info"]["update_every"]}
        return int(self._state["n_recorded"])

    def finish(self) -> dict:
        """The result (``_online``'s dict); ends the recording with the last problem given."""
        if self.result is None:
            self.advance(self.prob, final=True)
        return self.result


def _online_loop(prob: Problem, mode: str, timings: dict):
    """One keyframe at a time; the factors are the batch graph's, linearised causally (the
    magnetometer's at the causal initial guess, the SLAM's at the estimates when the sample
    arrives). Records each keyframe's estimate (iSAM2: when first solved, or the gyro's prediction
    from the last solve; fixed-lag: when it leaves the window) and the per-update cost. A
    generator (:class:`OnlineGraph`): it yields its records when it has added every keyframe of
    the problem it holds and is sent ``(problem, final)``, the next (a longer recording's)."""
    p = prob.p
    K = prob.n_kf
    if mode != prob.mode:
        raise ValueError(f"online loop: mode {mode!r}, but its problem was prepared for {prob.mode!r} "
                         "(Problem(..., mode=))")
    fixed_lag = mode == "fixed_lag"
    # iSAM2 with a bounded history: the fixed-lag smoother's marginalisation, but each state
    # reported when first solved (causal); decided once, in Problem (params.windowed_mode)
    windowed = prob.windowed
    lag = float(p.lag_s if fixed_lag else (p.isam2_history_s or 0.0))
    thr = gtsam.ISAM2ThresholdMap()
    base = float(p.isam2_relinearize_threshold)
    thr.insert(("x", np.full(3, base)))
    thr.insert(("b", np.full(3, base * 0.1)))
    # A and C enter only linearised SLAM factors (exact quadratics in their local coordinates) and
    # weak priors/drift links: relinearising them buys nothing and would re-eliminate every SLAM
    # factor, i.e. the whole history
    thr.insert(("a", np.full(3, 1.0)))
    thr.insert(("c", np.full(3, 1.0)))
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(thr)
    ip.relinearizeSkip = int(p.isam2_relinearize_skip)
    # QR on real data: BROAD's gyro (0.1 °/s at 286 Hz) gives the AHRS factors ~1e6 times the
    # information of the priors, and iSAM2's undamped Cholesky then reported an "indeterminate
    # system" at the second keyframe (LM's damping hides it in batch)
    ip.setFactorization(str(p.isam2_factorization).upper())
    # slot reuse scans every factor slot on each update (O(history)); only the fixed-lag smoother
    # (which removes factors when it marginalises) needs it
    ip.findUnusedFactorSlots = windowed
    # check only the cliques the update touched for relinearisation (the full check is O(history);
    # the partial one makes the keys relinearised depend on the tree's shape: docs/smoother.md)
    ip.enablePartialRelinearizationCheck = bool(p.isam2_partial_relinearize_check)
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(float(p.isam2_wildfire_threshold))
    ip.setOptimizationParams(gn)
    solver = gtsam.IncrementalFixedLagSmoother(lag, ip) if windowed else gtsam.ISAM2(ip)
    view = _EstimateView(solver)

    t_start = time.perf_counter()
    # factors independent of the solver's state, built in bulk
    if p.online_mag_linearize == "initial_guess":
        R0 = prob.initial_guess()  # (its gate's reference dip is the whole sequence's median)
    else:
        R0 = prob.initial_orientation(prob.kf_grav[0], prob.kf_mag[0] if prob.use_mag else None)[None]
    sup = prob.mag_supervisor(R0[0]) if p.online_mag_linearize != "initial_guess" else None
    dist_gain = float(p.mag_disturbance_gain or 0.0)
    iron = online_iron(prob, sup) if sup is not None and p.online_mag_calibration == "auto" else None
    t_look = float(prob.lookahead_s or 0.0)
    # each keyframe's SLAM samples of an update in one factor, and (iSAM2) its heading rows three
    # keyframes a factor: the same Gaussian in fewer GTSAM objects; else a factor per row
    stack_rows = bool(p.online_stacked_rows)
    every = p.update_every
    if every is None:
        dt_kf = float(np.median(np.diff(prob.kf_t))) if K > 1 else 0.1
        # iSAM2: a solve every 3 keyframes, the 2 between predicted with the gyro (causal; BROAD 22
        # trials 2.024 -> 2.020 deg on 4422e39, 1.743 -> 1.775 on 13a4f00; sim:thesis 0.245 -> 0.250;
        # 1.8x the throughput; every 5: 2.039). Fixed-lag: one update per ~0.6 s of keyframes (its
        # states are reported lag_s late anyway; BROAD 22 trials 1.573 -> 1.561 deg from ~0.1 to
        # ~0.3 s, held-out half 1.142 -> 1.142, 1.4x the throughput; ~0.6 s: 1.401 -> 1.393, dev
        # 1.765 -> 1.736, held out 1.038 -> 1.050, all-real keyframe rate 0.954 -> 0.956, camera
        # rate 1.112 -> 1.080, 1.35x the throughput: half the updates and half the marginals at
        # the window's old end, each of which walks the whole window)
        every = max(1, int(round(FIXED_LAG_UPDATE_S / dt_kf))) if fixed_lag else 3
    first_prob = prob
    rec_R, rec_cov, rec_b = np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    rec_A, rec_C = np.zeros((0, 3, 3)), np.zeros((0, 3, 3))
    rec_turn = np.zeros(0)  # the graph's heading frame less the nav's when each record was made (OnlineIron.turn)

    def build(k_from: int, final: bool):
        """The factors independent of the solver's state for keyframes k_from on (in bulk), and
        the records grown to the problem's keyframes (live: each call a longer recording)."""
        nonlocal gb, K, ahrs, grav, mag, due, due_first, pending, rest_due, dR_all, dt_kf, dQ, rec_R, rec_cov, rec_b, rec_A, rec_C
        nonlocal rec_turn
        nonlocal kf_t, mag_norm, gyr_norm, bias_of_kf, ahead_due, ahead_lo, ahead_hi, slam_kf, slam_known_t
        t_b = time.perf_counter()
        if prob is not first_prob and p.online_mag_linearize == "initial_guess":
            raise ValueError("online_mag_linearize='initial_guess' needs the whole recording (not live)")
        gb = GraphBuilder(prob)
        K = prob.n_kf
        k_ahrs = np.arange(max(k_from - 1, 0), K - 1)
        ahrs = dict(zip(k_ahrs.tolist(), gb.ahrs_factors(k_ahrs))) if k_ahrs.size else {}
        # the aiding factors of keyframe i join the graph at keyframe due[i]: at once (iSAM2, causal)
        # or once the look-ahead their measurements use has arrived (fixed-lag; a recording that
        # goes on: not before it has)
        due = prob.aiding_due()
        if not final and t_look > 0:
            # (the last keyframe before t_i + the look-ahead, up to TIME_TOL_S as aiding_due reads it)
            due[(due == K - 1) & (prob.kf_t[K - 1] < prob.kf_t + t_look - TIME_TOL_S)] = K
        due_first = int(due[0])  # (the first update waits for it: read per keyframe)
        # (only those not in the graph yet: keyframes within the look-ahead before k_from on)
        i_lo = 0 if k_from == 0 else count_before(prob.kf_t, prob.kf_t[k_from - 1] - t_look)
        aid = i_lo + np.flatnonzero(prob.aiding[i_lo:])
        aid = aid[due[aid] >= k_from]
        grav = dict(zip(aid.tolist(), gb.gravity_factors(aid))) if aid.size else {}
        if prob.use_mag and p.online_mag_linearize == "initial_guess":
            aid_m = np.flatnonzero(prob.mag_aiding)
            mag = dict(zip(aid_m.tolist(), gb.mag_factors(aid_m, R0[aid_m])))
        else:  # built when due, at the solver's estimate
            mag = set((i_lo + np.flatnonzero(prob.mag_aiding[i_lo:])).tolist()) if prob.use_mag else None
        pending = {}
        for i in aid.tolist():
            pending.setdefault(int(due[i]), []).append(i)
        rest_due = {}  # zero-rotation factors (k-1, k), once k's window has passed
        for i in (i_lo + np.flatnonzero(prob.rest_kf[i_lo + 1:] & prob.rest_kf[i_lo:-1])).tolist():
            if due[i + 1] >= k_from:
                rest_due.setdefault(int(due[i + 1]), []).append(i)
        n = K - len(rec_R)
        rec_R = np.concatenate([rec_R, np.zeros((n, 3, 3))])
        rec_cov = np.concatenate([rec_cov, np.zeros((n, 3, 3))])
        rec_b = np.concatenate([rec_b, np.zeros((n, 3))])
        rec_A = np.concatenate([rec_A, np.full((n, 3, 3), np.nan)])
        rec_C = np.concatenate([rec_C, np.full((n, 3, 3), np.nan)])
        rec_turn = np.concatenate([rec_turn, np.zeros(n)])
        dR_all = fx.mat(prob.kf_step_q)
        dt_kf = np.diff(prob.kf_t)
        dQ = dt_kf[:, None, None] * prob.gyro_cov_ct  # the gyro's covariance over each keyframe step
        dt_kf = dt_kf.tolist()
        # per-keyframe numbers the loop reads one at a time, as Python floats
        kf_t, gyr_norm, bias_of_kf = prob.kf_t.tolist(), prob.kf_gyr_norm.tolist(), prob.bias_of_kf.tolist()
        if prob.use_slam:  # each sample's keyframe and the time it is judged by
            slam_kf, slam_known_t = prob.slam_kf.tolist(), prob.slam_known_t.tolist()
        mag_norm = prob.mag_norm.tolist() if prob.use_mag else None
        if sup is not None and t_look > 0:
            ahead_due = np.minimum(due, K - 1)
            ahead_lo, ahead_hi = _norms_ahead(prob, ahead_due, min(sup.min_undist, t_look))
            ahead_due, ahead_lo, ahead_hi = ahead_due.tolist(), ahead_lo.tolist(), ahead_hi.tolist()
        if iron is not None:
            iron.use_problem(prob)
        timings["online_build_s"] = timings.get("online_build_s", 0.0) + time.perf_counter() - t_b

    gb = ahrs = grav = mag = due = due_first = pending = rest_due = dR_all = dt_kf = dQ = None
    kf_t = mag_norm = gyr_norm = bias_of_kf = ahead_due = ahead_lo = ahead_hi = slam_kf = slam_known_t = None
    prob, final = yield None  # the caller's first problem (OnlineGraph.advance)
    build(0, final)
    heading_free = not prob.use_mag
    use_slam = prob.use_slam
    # (iSAM2 with a SLAM stream) the SLAM factors' linearisation points as GTSAM values, from which
    # each factor copies its keys: every keyframe's X as recorded, i.e. as x_lin gives it (a
    # predicted one's from its update's new values; a solved one's estimate, read again with A and C
    # by one calculateEstimate(keys): the same retraction as calculateEstimateRot3's, bit for bit)
    # — no Rot3 inserted through pybind per point (~35 k instructions each; the backlog's ~540)
    lin_store = gtsam.Values() if use_slam and not windowed else None
    aligned = False
    A = None
    Cs: dict = {}  # mount key -> C
    As: dict = {}  # drift key -> A
    c_first = c_last = 0  # the first and the last drift key in use
    mount = getattr(prob, "drift_key_mount", {})  # drift key -> mount key (Cs are by mount key)
    last_attempt = -np.inf
    slam_next = 0
    slam_pending: list[int] = []
    lin_kinds: list[tuple[str, int]] = []
    lin_slots: list[int] = []
    update_ms = []
    window: dict[int, np.ndarray] = {}  # keyframes still in the solver -> latest estimate
    bias_cur = prob.bias_rest.copy()
    bias_turn = -(bias_cur - prob.bias_rest)  # the prediction's bias correction per second
    corr_of_dt: dict = {}  # its rotation over a keyframe step, per step length (a few distinct ones)
    last_bias_key = None
    nf, nv, stamps, new_kinds, batch = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [], []
    R_last = R0[0]
    gauge_to_A = False
    hp_pos = hp_slot = None  # X_0's heading prior: its position in the first update, its slot
    C_ref = None  # the mount estimate at which the SLAM factors were last linearised
    ac_solved = None  # (A, C) of c_first as the solver last estimated them (None: not in the solver yet)

    def read_alignment():
        """As, Cs of the drift keys in use and (A, C) of c_first, from the solver's estimate: once
        per update (the records, the re-linearisation check and the next factors use them)."""
        A_now = {jc: view.atRot3(akey(jc)).matrix() for jc in {c_first, c_last}}
        C_now = {m: view.atRot3(ckey(m)).matrix() for m in {mount[c_first], mount[c_last]}}
        return A_now, C_now, (A_now[c_first], C_now[mount[c_first]])
    # (only an estimated mount moves far: a known one is refined by tenths of a degree)
    relin_thr = (float(p.online_slam_relinearize_rad or 0.0)
                 if not windowed and use_slam and prob.slam_alignment.camera_to_imu == "estimated" else 0.0)
    # (and every relin_every_s of keyframes whatever the mount: the SLAM factors then follow the X
    # keys iSAM2 relinearises, which otherwise meet them linearised where they joined)
    relin_every_s = float(p.online_slam_relinearize_every_s or 0.0) if not windowed and use_slam else 0.0
    relins: list[float] = []
    # (and each factor once a key of it the update touched has moved follow_thr from the factor's
    # linearisation point: the SLAM factors follow the keys iSAM2 itself relinearises; the
    # threshold is the camera-rate regime's, params.resolve_slam_regime)
    follow_thr = prob.slam_regime.follow_rad if not windowed and use_slam else 0.0
    follow = _SlamFollow(follow_thr) if follow_thr > 0 else None
    new_slam_lin: list = []  # (position in new_kinds, keyframe, drift key, mount key, X, A, C at linearisation)
    solved_upto = -1  # the keyframes up to this one are in the solver
    was_aligned = False
    tilt_due = None  # windowed: (from when, the SLAM world's vertical), held once the poses fill the window
    mag_due: list[tuple[int, int]] = []  # (keyframe, keyframe at which its field became usable)
    cov_every_s = float(p.covariance_every_s)
    cov_upto = -1  # fixed-lag: the keyframes up to this one hold their covariance

    est_now = None  # windowed: the solver's whole estimate (the window's), once per update

    def estimate_now():
        nonlocal est_now
        if est_now is None:
            est_now = solver.calculateEstimate()
        return est_now

    def x_lin(idx):
        """The linearisation points of keyframes ``idx`` (an int array), in one array: the
        window's latest estimate where it holds one, else the record."""
        out = rec_R[idx]
        for j, i in enumerate(idx.tolist()):
            if i in window:
                out[j] = window[i]
        return out

    def mag_factors_now(items):
        """The magnetometer factors of keyframes i that became due at keyframe k ((i, k) in time
        order), linearised at the current estimate (a keyframe not solved yet: its prediction)."""
        ks = [i for i, _ in items]
        if isinstance(mag, dict):
            return [mag[i] for i in ks], 1
        # fixed-lag: the window's estimate in one call (~40 keys) holds them all, the factors copy
        # their linearisation points from it (no Values of Rot3 built: 18 us an insert)
        est = estimate_now() if windowed and ks[-1] <= solved_upto else None
        Rl = np.array([(est if est is not None else view).atRot3(X(i)).matrix() if i <= solved_upto else window[i]
                       for i in ks])
        gate = extra = field = None
        if sup is not None:
            dips = prob.mag_dip(Rl, ks)
            gate, extra = [], []
            field = prob.kf_mag[ks].copy() if iron is not None else None  # (None: the keyframes' own)
            for j, (i, k_due) in enumerate(items):
                dip = float(dips[j])
                extra.append(sup.heading_sigma(mag_norm[i], dip, dist_gain))
                ahead = ()
                if t_look > 0:  # the field's norm up to min_undisturbed_s past t_i (known at k_due)
                    if k_due == ahead_due[i]:  # its extremes, found for every keyframe in bulk (build)
                        ahead = (ahead_lo[i], ahead_hi[i]) if ahead_lo[i] <= ahead_hi[i] else ()
                    else:  # pragma: no cover - an item due at another keyframe than the problem says
                        hi = min(kf_t[i] + min(sup.min_undist, t_look), kf_t[k_due])
                        sel = np.arange(i + 1, k_due + 1)
                        sel = sel[prob.kf_mag_count[sel] > 0]
                        ahead = prob.mag_norm[sel[prob.kf_t[sel] <= hi]]
                ok = sup.step(kf_t[i], mag_norm[i], dip, gyr_norm[i], ahead)
                if iron is not None:  # the online calibration's field where its regime and supervisor say so
                    h = iron.step(i, Rl[j], ok, kf_t[i], gyr_norm[i])
                    if h is not None:
                        field[j], extra[j], ok = h, iron.heading_sigma_extra(float(prob.kf_gyr_norm[i])), True
                        calibrated_used[i] = (h, extra[j])
                    elif not iron.raw_usable:  # (an iron on the board from the start: in the raw field too)
                        ok = False
                        calibrated_used[i] = None
                gate.append(ok)
        # keyframes not solved yet are in this update's new values at their prediction (iSAM2's
        # causal case: every one), so the factors copy their linearisation points from there
        lin = nv if ks[0] > solved_upto else est
        stacked = stack_rows and not windowed and len(ks) <= FEW_MAG_FACTORS
        return gb.mag_factors(ks, Rl, gate=gate, extra_sigma=extra, field=field, lin_values=lin,
                              stacked=stacked), (3 if stacked else 1)

    # the keyframes whose heading factor the online calibration decided: its field and σ, or None
    # (refused: an iron on the board from the start is in the raw field too) — kept for the final
    # re-linearisation (_isam2_relinearize), which rebuilds the others as the batch's
    calibrated_used: dict[int, tuple | None] = {}
    predicted: list[int] = []  # keyframes predicted since the last flush_predicted

    def predict(k):
        """iSAM2's record of a keyframe it does not solve (updates every ``every`` keyframes):
        the gyro's prediction from the last solved one (the rest of its record in bulk:
        :func:`flush_predicted`)."""
        rec_R[k] = window[k]
        if iron is not None:  # (else 0, as the records were grown)
            rec_turn[k] = iron.turn
        predicted.append(k)

    def flush_predicted():
        """The rest of the records of the keyframes predicted since the last call, all at once (one
        numpy step per position in a run of predictions, not per keyframe): the bias and the
        alignment of the keyframe before (what was known when each was predicted: the last
        solve's), the covariance propagated with the gyro from the keyframe before (causal). Done
        before the records are handed out."""
        if not predicted:
            return
        ks = np.array(predicted)
        predicted.clear()
        # position in its run of consecutive predictions (the keyframe before a run was solved)
        idx = np.arange(len(ks))
        pos = idx - np.maximum.accumulate(np.where(np.r_[True, np.diff(ks) != 1], idx, 0))
        for d in range(int(pos.max()) + 1):
            sel = ks[pos == d]
            rec_b[sel] = rec_b[sel - 1]
            rec_A[sel], rec_C[sel] = rec_A[sel - 1], rec_C[sel - 1]
            if p.covariance:
                D = dR_all[sel - 1]
                rec_cov[sel] = np.swapaxes(D, 1, 2) @ rec_cov[sel - 1] @ D + dQ[sel - 1]

    def record(keys):
        src = estimate_now() if fixed_lag else view  # (fixed-lag: several keys, read from one estimate)
        for i in keys:
            rec_R[i] = src.atRot3(X(i)).matrix()
            rec_b[i] = np.asarray(src.atPoint3(B(bias_of_kf[i])))
        if iron is not None:  # (else 0, as the records were grown)
            rec_turn[keys] = iron.turn
        if ac_solved is not None:  # A and C as the solver last estimated them (read once per update)
            rec_A[keys], rec_C[keys] = ac_solved
        if p.covariance:
            nonlocal cov_upto
            if fixed_lag:
                # the marginals of the keyframes leaving within covariance_every_s, all from the
                # state at the first one's record (after the first, the tree's cached separator
                # marginals make each cheap): 0.1-0.2 s less of the future than at their own
                for i in keys:
                    if i <= cov_upto:
                        continue
                    j = i
                    while (j + 1 <= solved_upto and j + 1 in window
                           and prob.kf_t[j + 1] - prob.kf_t[i] < cov_every_s - TIME_TOL_S):
                        j += 1
                    for m in range(i, j + 1):
                        rec_cov[m] = solver.marginalCovariance(X(m))
                    cov_upto = j
            else:
                # one marginal per update, propagated with the gyro to the rest of the (consecutive) keys
                i0 = keys[0]
                rec_cov[i0] = solver.marginalCovariance(X(i0))
                for i in keys[1:]:
                    D = dR_all[i - 1]
                    rec_cov[i] = D.T @ rec_cov[i - 1] @ D + dQ[i - 1]

    # (full-history iSAM2) the SLAM's backlog at its join: the samples of keyframes solved more than
    # this long before the join's keyframe enter on A and C alone (held_backlog)
    backlog_s = None if p.online_slam_backlog_s is None else float(p.online_slam_backlog_s)
    join_info: dict = {}  # the join's update: samples held on A and C, variables re-eliminated (info)

    def held_backlog(ss):
        """The join's SLAM samples ``ss`` less those of keyframes the solver estimated more than
        ``backlog_s`` before t_k, which are added here as factors on their A_j and C_m alone, each
        keyframe held at the solver's estimate now (what is known now: causal). On its keyframe each
        would make the join's update re-eliminate the whole history with A and C in every
        separator (iSAM2's batch step); the keyframes' records are made already, what their samples
        still tell is the alignment (sim:thesis seeds 0-4: docs/smoother.md). Returns the rest."""
        kf_s = prob.slam_kf[ss]
        held = (kf_s <= solved_upto) & (prob.kf_t[kf_s] < kf_t[k] - backlog_s - TIME_TOL_S)
        if not held.any():
            return ss
        sh = ss[held]
        kfs = np.unique(prob.slam_kf[sh]).tolist()
        # (the full back-substitution's: calculateEstimate's old keys are wildfire-stale by up to
        # isam2_wildfire_threshold, by how the tree is shaped; once a run, ~0.3 ms on sim:thesis)
        est = solver.calculateBestEstimate()
        Xd = dict(zip(kfs, _rot_matrices(est, [X(i) for i in kfs])))
        join_info["slam_backlog_held"] = len(sh)
        Xh = np.array([Xd[i] for i in prob.slam_kf[sh].tolist()])
        runs = gb.slam_alignment_runs(sh) if stack_rows else np.arange(len(sh))
        bounds = runs.tolist() + [len(sh)]
        for s0, s1, f in zip(bounds, bounds[1:], gb.slam_alignment_factors(sh, Xh, As, Cs, lin_store, runs=runs)):
            new_kinds.append((("a", tuple(sh[s0:s1].tolist())), nf.size()))
            nf.add(f)
        return ss[~held]

    for k in itertools.count():
        while k >= K and not final:  # every keyframe of this problem is in: the caller's next one
            n_rec = (min(window) if window else K) if fixed_lag else K
            flush_predicted()
            prob, final = yield {"rec_R": to_nav_frame(rec_R, rec_turn), "rec_b": rec_b, "rec_cov": rec_cov if p.covariance else None,
                                 "n_recorded": n_rec, "update_ms": update_ms, "update_every": int(every),
                                 "iron_state": iron.state() if iron is not None else None}
            build(k, final)
            mount = getattr(prob, "drift_key_mount", {})  # (live: the problem grown by what arrived)
        if k >= K:
            break
        if k > 0:
            dt = dt_kf[k - 1]
            corr = corr_of_dt.get(dt)
            if corr is None:
                corr = corr_of_dt[dt] = rot.exp_matrix(bias_turn * dt)
            R_pred = R_last @ dR_all[k - 1] @ corr
            nf.add(ahrs[k - 1])
        else:
            R_pred = R0[0]
        R_last = R_pred
        fx.insert_rot3(nv, X(k), R_pred)
        if windowed:  # (the windowed solvers' clock)
            stamps[X(k)] = kf_t[k]
        window[k] = R_pred
        j = bias_of_kf[k]
        if j != last_bias_key:
            nv.insertPoint3(B(j), bias_cur)
            walk = None if iron is None else iron.bias_walk()  # (slower while the field is disturbed)
            nf.add(gb.bias_prior(j) if last_bias_key is None else gb.bias_between(last_bias_key, j, walk))
            last_bias_key = j
        if windowed:
            stamps[B(j)] = kf_t[k]  # refreshed while in use (a future stamp would advance the clock)
        for i in rest_due.pop(k, []):
            nf.add(gb.rest(i))
        now = pending.pop(k, [])
        g_scale = iron.gravity_sigma_scale() if iron is not None else 1.0  # (wider in an episode: iSAM2)
        # (in an episode the keyframes' factors rebuilt at the scale, in one call)
        for f in ([grav[i] for i in now] if g_scale == 1.0 or not now else gb.gravity_factors(now, sigma_scale=g_scale)):
            nf.add(f)
        # a measured field in the window: its factor is built at the update (all of an update's
        # at once), at the estimate known then, which is the one known now
        if now and mag is not None:
            mag_due.extend((i, k) for i in now if i in mag)
        # SLAM samples of segment k-1 are complete now (t_s < t_k)
        if use_slam:
            while (slam_next < len(slam_kf) and slam_kf[slam_next] < k
                   and slam_known_t[slam_next] <= kf_t[k]):  # arrived and judged by t_k
                slam_pending.append(slam_next)
                slam_next += 1
        batch.append(k)
        # the first update waits for X_0's aiding factors (before them nothing observes the tilt)
        scheduled = len(batch) >= every and k >= due_first
        if not fixed_lag:
            scheduled = scheduled or solved_upto < 0  # iSAM2 solves its first keyframe at once
            if not scheduled:  # also the last keyframe: its estimate must not depend on the recording ending
                predict(k)
        if not scheduled and (k < K - 1 or not final):
            continue
        if mag_due:
            fs, per = mag_factors_now(mag_due)  # (per: keyframes a factor)
            for c, f in zip(range(0, len(mag_due), per), fs):
                new_kinds.append((("m", tuple(i for i, _ in mag_due[c:c + per])), nf.size()))
                nf.add(f)
            mag_due = []
        if heading_free and solved_upto < 0:
            hp_pos = nf.size()
            nf.add(gb.heading_prior(0, window[0]))
        # ---- SLAM factors of the samples now complete (built once per update: the numpy work
        # has a fixed cost per call)
        if use_slam:
            # A and C join with the first poses (C: the hand-eye on what is known, else the stream's
            # provisional mount, weakly held and refined by the graph)
            if not aligned and slam_pending and prob.kf_t[k] - last_attempt >= 1.0:
                last_attempt = prob.kf_t[k]
                hist = x_lin(np.arange(k + 1))
                # (not at an unchecked provisional mount: windowed, the marginalised SLAM factors
                # would keep its error (sim:thesis as a recording, identity 120 deg off: C stayed 68
                # deg off); full-history iSAM2 re-linearises them, but its estimate had gone with
                # the wrong mount till then: whole 0.55 -> 0.47 deg there, seed 0)
                tilts: dict = {}  # (each segment's free fit's tilt from level)
                A, C0, ok = prob.handeye(hist, upto_t=prob.kf_t[k], mount_required=True, tilts=tilts)
                if windowed:  # samples of keyframes already marginalised cannot be attached
                    slam_pending = [s_ for s_ in slam_pending if int(prob.slam_kf[s_]) in window]
                if ok and slam_pending:
                    aligned = True
                    c_first = c_last = int(prob.slam_drift_key[slam_pending[0]])
                    Cs = {mount[c_first]: C0}
                    As = {c_first: A}
                    fx.insert_rot3(nv, akey(c_first), A)
                    fx.insert_rot3(nv, ckey(mount[c_first]), C0)
                    nf.add(gb.align_prior(akey(c_first), A))
                    nf.add(gb.mount_prior(ckey(mount[c_first]), C0))
                    # (a gravity-aligned SLAM world: its vertical, A's segment's, the first known; a
                    # re-initialised segment joins at the last A, no fit of its own to check its level
                    # against: not held)
                    tilt = gb.world_tilt_prior(akey(c_first), A, tilts[min(tilts)])
                    if tilt is not None and windowed:
                        # (windowed: once the poses have filled the window; in the join's update, with
                        # C and the heading set by its first poses, the tilt's pull went into C about
                        # the body's vertical and the heading, marginalised there: camera run 1
                        # fixed-lag 1.140 -> 1.674°, a window later 1.098°)
                        tilt_due = (float(prob.kf_t[k]) + lag, tilt)
                    elif tilt is not None:
                        nf.add(tilt)
                    C_ref = C0
                    gauge_to_A = heading_free and not windowed  # X_0's prior is dropped (below)
                    if (heading_free and windowed and prob.slam_alignment.camera_to_imu == "estimated"
                            and at_camera_rate(median_pose_interval_s(prob.slam_t[slam_pending]))):
                        # (windowed, no magnetometer, an estimated mount, poses at a camera's rate: A's
                        # heading held at its fit. X_0's gauge is marginalised long before; with A's loose
                        # prior alone, A's heading and the window's drifted together after the join: EuRoC
                        # camera run 4, poses of unsaid kind joined at the gyro's choice, 19° within 3 s)
                        nf.add(gb.heading_prior(0, A, key=akey(c_first), sigma=WINDOWED_A_HEADING_SIGMA_RAD))
            if aligned and windowed:  # a sample judged late may belong to a marginalised keyframe
                slam_pending = [s_ for s_ in slam_pending if int(prob.slam_kf[s_]) in window]
            if aligned and slam_pending:
                ss = np.array(slam_pending)
                for jc in np.unique(prob.slam_drift_key[ss]):
                    jc = int(jc)
                    if jc > c_last:
                        if mount[jc] not in Cs:  # (a drift slot passed: not a re-initialisation alone)
                            Cs[mount[jc]] = Cs[mount[c_last]]
                            fx.insert_rot3(nv, ckey(mount[jc]), Cs[mount[jc]])
                        As[jc] = As[c_last]
                        fx.insert_rot3(nv, akey(jc), As[jc])
                        for f in gb.drift_between(c_last, jc, As[c_last]):
                            nf.add(f)
                        c_last = jc
                if lin_store is not None:  # (this update's keyframes and new A, C: in its new values)
                    lin_store.insert_or_assign(nv)
                if lin_store is not None and backlog_s is not None and not was_aligned:
                    ss = held_backlog(ss)
                    slam_pending = ss.tolist()
                if ss.size:
                    Xs = x_lin(prob.slam_kf[ss])
                    runs = gb.slam_runs(ss) if stack_rows else np.arange(len(ss))
                    bounds = runs.tolist() + [len(ss)]  # (each factor's samples as a slice of the list)
                    for s0, s1, f in zip(bounds, bounds[1:], gb.slam_factors(ss, Xs, As, Cs, runs=runs, lin_values=lin_store)):
                        new_kinds.append((("s", tuple(slam_pending[s0:s1])), nf.size()))
                        nf.add(f)
                        if follow is not None:
                            jd, md = int(prob.slam_drift_key[ss[s0]]), int(prob.slam_mount_key[ss[s0]])
                            new_slam_lin.append((len(new_kinds) - 1, int(prob.slam_kf[ss[s0]]), jd, md, Xs[s0], As[jd], Cs[md]))
                slam_pending = []
            if gauge_to_A:  # the heading gauge, now on A (after the SLAM factors: the slots' order)
                nf.add(gb.heading_prior(0, As[c_first], key=akey(c_first)))
                gauge_to_A = False
            if aligned and windowed:  # (the windowed solvers' clock)
                # the drift keys' A in use and the one mount C alive (docs/conventions.md, facts):
                # the windowed modes have no drift chain (GTSAM's fixed-lag smoother fails
                # marginalising one, borglab/gtsam#1752; mode_params), a re-initialised SLAM's new
                # world an A of its own, unlinked, and every segment the one C
                for jc in range(c_first, c_last + 1):
                    if jc in As:
                        stamps[akey(jc)] = kf_t[k]
                for m in Cs:
                    stamps[ckey(m)] = kf_t[k]
        if tilt_due is not None and kf_t[k] >= tilt_due[0]:
            nf.add(tilt_due[1])
            tilt_due = None
        # ---- solver update
        t0 = time.perf_counter()
        solved_upto = k
        if fixed_lag:
            t_now = kf_t[k]
            t_old = t_now - p.lag_s
            leaving = sorted(i for i in window if i < batch[0] and kf_t[i] < t_old)
            if leaving:
                record(leaving)  # their final estimates: this update marginalises them
                for i in leaving:
                    del window[i]
            solver.update(nf, nv, stamps)
        elif windowed:
            solver.update(nf, nv, stamps)
            for i in [i for i in window if prob.kf_t[i] < float(prob.kf_t[k]) - lag]:
                del window[i]
        else:
            # the heading gauge passes from X_0's prior to one on A once the SLAM joins (else the
            # gyro's dead reckoning from X_0 would pull A, and the reported heading, as the bias is learnt)
            drop = [hp_slot] if (hp_slot is not None and aligned) else []
            newest = [X(k), B(last_bias_key)]
            if aligned:
                newest += [akey(c_first), ckey(mount[c_first]), akey(c_last), ckey(mount[c_last])]
            # the update in which the SLAM's backlog joins: only the newest states to the root (by
            # default iSAM2 puts every key of the new factors last, i.e. hundreds of keyframes in
            # one dense root clique: that update and the marginal after it took 2.8 s and 6.4 s on
            # sim:thesis, 9 of the run's 9.7 s)
            backlog = aligned and not was_aligned
            was_aligned = aligned
            swap = follow.add_stale(gb, prob, view, lin_kinds, lin_slots, nf) if follow is not None else None
            res = solver.update(nf, nv, drop + (swap[0] if swap else []), _newest_last(newest) if backlog else None)
            if backlog:
                join_info["slam_join_reeliminated"] = int(res.getVariablesReeliminated())
                join_info.setdefault("slam_backlog_held", 0)
            if drop:
                hp_slot = None
            new_idx = list(res.getNewFactorsIndices())
            if hp_pos is not None:
                hp_slot, hp_pos = int(new_idx[hp_pos]), None
            n_lin = len(lin_kinds)
            for kind, pos in new_kinds:  # the iSAM2 slots of the linearised factors
                lin_kinds.append(kind)
                lin_slots.append(int(new_idx[pos]))
            if follow is not None:
                if swap:
                    follow.swapped(swap, new_idx, lin_slots)
                follow.register(n_lin, new_slam_lin)
                new_slam_lin = []
                follow.check(res.getMarkedKeys(), view)
            if aligned:
                As, Cs, ac_solved = read_alignment()
            if aligned and (relin_thr > 0 or relin_every_s > 0):
                # the SLAM factors were linearised at the A and C known when they joined: once the
                # estimate has moved (the provisional mount refined as rotation accumulates), all
                # of them again at the current estimate (causal: what is known now)
                due_relin = relin_every_s > 0 and kf_t[k] - (relins[-1] if relins else kf_t[0]) >= relin_every_s
                if due_relin or (relin_thr > 0 and rot.angle_between_matrices(Cs[mount[c_last]], C_ref) > relin_thr):
                    est_relin = _relinearize_slam(solver, gb, prob, lin_kinds, lin_slots, newest)
                    if follow is not None and est_relin is not None:
                        follow.relinearized_all(est_relin)
                    As, Cs, ac_solved = read_alignment()
                    C_ref = Cs[mount[c_last]]
                    relins.append(float(prob.kf_t[k]))
        if aligned:
            view.keys.update((akey(c_first), ckey(mount[c_first]), akey(c_last), ckey(mount[c_last])))
            if windowed:  # (fixed-lag is windowed)
                As, Cs, ac_solved = read_alignment()
        if not fixed_lag:
            if scheduled:
                record([k])  # the others of the update were predicted when they came
            if lin_store is not None:  # the records just made and A, C as read: later SLAM factors' points
                lin_store.insert_or_assign(nv)
                keys = ([X(k)] if scheduled else []) + (list(dict.fromkeys(
                    (akey(c_first), ckey(mount[c_first]), akey(c_last), ckey(mount[c_last])))) if aligned else [])
                if keys:
                    lin_store.insert_or_assign(solver.calculateEstimate(keys))
            for i in [i for i in window if i < k - 1]:
                del window[i]
        if not fixed_lag and scheduled:  # just read by record (X_k's bias key is the last)
            R_last, bias_cur = rec_R[k].copy(), rec_b[k].copy()
        else:
            R_last = view.atRot3(X(k)).matrix()
            bias_cur = np.asarray(view.atPoint3(B(last_bias_key)))
        window[k] = R_last
        bias_turn = -(bias_cur - prob.bias_rest)
        corr_of_dt = {}
        update_ms.append((time.perf_counter() - t0) * 1e3)
        nf, nv, stamps, new_kinds, batch = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [], []
        est_now = None
    # ---- the end
    if batch:  # keyframes after the last update (live, OnlineGraph.finish: offline the last one's update is forced)
        t0 = time.perf_counter()
        if windowed:
            solver.update(nf, nv, stamps)
        else:
            solver.update(nf, nv)
        update_ms.append((time.perf_counter() - t0) * 1e3)
        est_now = None
        if aligned:
            view.keys.update((akey(c_first), ckey(mount[c_first]), akey(c_last), ckey(mount[c_last])))
            As, Cs, ac_solved = read_alignment()
    if fixed_lag:
        rest = sorted(window)
        step = every
        for i in range(0, len(rest), step):  # as in the loop: one marginal per update's worth
            record(rest[i:i + step])
    flush_predicted()
    est = solver.calculateEstimate()
    final_R, final_b = rec_R.copy(), rec_b.copy()
    if not windowed:
        if p.isam2_final_relinearize and lin_kinds:
            est = _isam2_relinearize(solver, gb, prob, est, lin_kinds, lin_slots, aligned, int(p.n_outer),
                                     calibrated_used)
        final_R = _rot_matrices(est, [X(i) for i in range(K)])
        final_b = _bias_per_kf(est, prob)
    timings["online_s"] = time.perf_counter() - t_start
    um = np.array(update_ms)
    # the records in the nav frame (an iron on the board from the start: the graph's heading frame was turned)
    turn_last = iron.turn if iron is not None else 0.0
    final_R = to_nav_frame(final_R, np.full(K, turn_last))
    rec_R, rec_A = to_nav_frame(rec_R, rec_turn), to_nav_frame(rec_A, rec_turn)
    okA = ~np.isnan(rec_A[:, 0, 0])
    qA = np.full((K, 4), np.nan)
    qC = np.full((K, 4), np.nan)
    if okA.any():
        qA[okA] = rot.from_matrix(rec_A[okA])
        qC[okA] = rot.from_matrix(rec_C[okA])
    # the final A and C of the first drift segment (the reported alignment): their covariance read
    # from the solver when asked for
    align_keys = {"q_nav_slam": akey(c_first), "q_imu_cam": ckey(mount[c_first])} if use_slam and aligned else {}
    return {"rec_R": rec_R, "rec_cov": rec_cov if p.covariance else None, "rec_b": rec_b,
            "rec_A": qA, "rec_C": qC, "final_R": final_R, "final_b": final_b,
            "align_cov": FinalMarginals(solver, align_keys),
            "values": est, "use_slam": use_slam and aligned, "heading_free": heading_free,
            "c_first": c_first, "m_first": mount[c_first] if use_slam and aligned else 0, "solver": solver, "heading_turn_rad": turn_last,
            "iron_state": iron.state() if iron is not None else None, "iron": iron.summary() if iron is not None else None,
            "info": {"update_ms": um, "update_ms_median": float(np.median(um)) if um.size else 0.0,
                     "update_ms_p99": float(np.percentile(um, 99)) if um.size else 0.0,
                     "updates": int(um.size), "update_every": int(every),
                     "slam_relinearized_at_s": relins,
                     "slam_factors_followed": follow.n_swapped if follow is not None else 0,
                     **join_info,
                     # (iSAM2: the factors in its graph, the stacked rows' count of GTSAM objects)
                     "factors": None if windowed else int(solver.getFactorsUnsafe().nrFactors())}}


def _norms_ahead(prob: Problem, due: np.ndarray, span_s: float) -> tuple[np.ndarray, np.ndarray]:
    """For each keyframe i, the lowest and the highest field norm of the keyframes after it with a
    field, up to ``due[i]`` and at most ``span_s`` after t_i (lowest > highest where there is none):
    the norms the magnetometer supervisor checks ahead of a keyframe (fixed-lag's look-ahead), as
    their extremes — ``|n/ref − 1| > th`` holds for one of them exactly when it holds for the
    lowest or the highest (the test is monotone on either side of ``ref``)."""
    t = prob.kf_t
    K = len(t)
    idx = np.arange(K)
    last = np.minimum(count_upto(t, np.minimum(t + span_s, t[due])) - 1, due)  # (t_i + span_s up to TIME_TOL_S)
    lo, hi = np.full(K, np.inf), np.full(K, -np.inf)
    has = prob.kf_mag_count > 0
    for d in range(1, int((last - idx).max(initial=0)) + 1):
        i = idx[last >= idx + d]
        i = i[has[i + d]]
        lo[i] = np.minimum(lo[i], prob.mag_norm[i + d])
        hi[i] = np.maximum(hi[i], prob.mag_norm[i + d])
    return lo, hi


class FinalMarginals(Mapping):
    """The marginal covariances of a finished solver's keys (``{name: key}``), each computed when
    first read: a key deep in the Bayes tree (the first drift segment's A and C once the SLAM has
    run a while) needs the separator marginals from the root down to its clique (sim:thesis:
    ~4 ms, 2–4 % of fg-isam2's run) for a figure few callers read. The solver is not updated
    after the run, so the value is the one computed at its end. Empty where the solver cannot give
    them (keys marginalised by a windowed solver)."""

    def __init__(self, solver, keys: dict):
        self._solver, self._keys, self._cov = solver, dict(keys), None

    def _marginals(self) -> dict:
        if self._cov is None:
            try:
                self._cov = {name: self._solver.marginalCovariance(key) for name, key in self._keys.items()}
            except RuntimeError:  # pragma: no cover - marginalised alignment keys
                self._cov = {}
            self._solver = None  # (the solver's memory goes with the result's records)
        return self._cov

    def __getitem__(self, name):
        return self._marginals()[name]

    def __iter__(self):
        return iter(self._marginals())

    def __len__(self) -> int:
        return len(self._marginals())

    def __repr__(self) -> str:
        return repr(self._marginals()) if self._cov is not None else f"FinalMarginals({list(self._keys)}, not read yet)"


class _EstimateView:
    """Per-key estimates from an incremental solver (``calculateEstimate()`` of all values on every
    update would cost O(history) and dominated the per-update time)."""

    def __init__(self, solver):
        self.solver = solver
        self.keys: set = set()  # alignment keys known to be in the solver

    def atRot3(self, key):
        return self.solver.calculateEstimateRot3(key)

    def atPoint3(self, key):
        return self.solver.calculateEstimatePoint3(key)

    def exists(self, key):
        return key in self.keys


def _newest_last(keys) -> gtsam.KeyGroupMap:
    """iSAM2's ordering constraint: these keys eliminated last (the root clique), the rest as
    COLAMD orders them. For an update whose factors reach far into the past (the SLAM's backlog, a
    re-linearisation of every SLAM factor): iSAM2's default puts every key they touch last."""
    groups = gtsam.KeyGroupMap()
    for key in dict.fromkeys(keys):
        groups.insert2(key, 1)
    return groups


def _relinearize_slam(solver, gb, prob, lin_kinds, lin_slots, newest) -> gtsam.Values | None:
    """Swap iSAM2's SLAM factors for ones linearised at its current estimate (X, A, C) — the
    join's held backlog (kind "a") again on A and C alone, its keyframes held at that estimate;
    ``newest``: the keys kept at the root (the latest keyframe's). Returns that estimate (None:
    no SLAM factor yet)."""
    pos = [i for i, (kind, _) in enumerate(lin_kinds) if kind == "s"]
    held = [i for i, (kind, _) in enumerate(lin_kinds) if kind == "a"]  # (the backlog's on A and C alone)
    if not pos and not held:
        return None
    est = solver.calculateEstimate()
    nf = gtsam.NonlinearFactorGraph()
    for idx, build in ((pos, gb.slam_factors), (held, gb.slam_alignment_factors)):
        if not idx:
            continue
        sk, runs = _slam_runs_of(lin_kinds[i][1] for i in idx)
        Xk = _rot_matrices(est, [X(int(i)) for i in prob.slam_kf[sk]])
        As = {int(j): est.atRot3(akey(int(j))).matrix() for j in np.unique(prob.slam_drift_key[sk])}
        Cs = {int(m): est.atRot3(ckey(int(m))).matrix() for m in np.unique(prob.slam_mount_key[sk])}
        for f in build(sk, Xk, As, Cs, runs=runs, lin_values=est):  # (est holds every point)
            nf.add(f)
    pos = pos + held
    res = solver.update(nf, gtsam.Values(), [lin_slots[i] for i in pos], _newest_last(newest))
    for i, slot in zip(pos, list(res.getNewFactorsIndices())):
        lin_slots[i] = int(slot)
    return est


class _SlamFollow:
    """Full-history iSAM2's SLAM factors relinearised with their keys: each SLAM factor (a
    linearised Gaussian on X_k, A_j, C_m) remembers where it was linearised; after each update, the
    factors on the keys the update touched (iSAM2's marked keys: those it re-eliminated, among them
    every key it relinearised) whose key has moved more than ``thr`` (rad) from there are swapped,
    in the next update, for ones linearised at the estimate (the Huber weight with them). So the
    SLAM factors follow the estimate as iSAM2's own relinearisation moves the AHRS and gravity
    factors' (nonlinear) linearisation points, at a cost proportional to what the update touched
    (docs/smoother.md, camera rate)."""

    def __init__(self, thr: float):
        self.cos_thr = float(np.cos(thr))  # (the angle test on the trace: cos θ = (tr − 1) / 2)
        self.lin: dict[int, list] = {}  # lin index -> [keyframe, drift key, mount key, X, A, C at linearisation]
        self.of_key: dict[int, list[tuple[int, int]]] = {}  # key -> [(lin index, its slot in lin: 3 X, 4 A, 5 C)]
        self.stale: set[int] = set()
        self.n_swapped = 0

    def register(self, base: int, items) -> None:
        """The SLAM factors just added: ``items`` (position among the update's linearised factors,
        keyframe, drift key, mount key, X, A, C), their lin indices from ``base``."""
        for pos, kf, j, m, Xl, Al, Cl in items:
            i = base + pos
            self.lin[i] = [kf, j, m, Xl, Al, Cl]
            for key, slot in ((X(kf), 3), (akey(j), 4), (ckey(m), 5)):
                self.of_key.setdefault(key, []).append((i, slot))

    def check(self, marked, view) -> None:
        """The factors on a touched key that has moved past the threshold: stale (swapped next update)."""
        for key in marked:
            ids = self.of_key.get(key)
            if ids:
                R = view.atRot3(key).matrix()
                lin, c = self.lin, 2.0 * self.cos_thr + 1.0
                self.stale.update(i for i, slot in ids if float(np.einsum("ij,ij->", lin[i][slot], R)) < c)

    def add_stale(self, gb, prob, view, lin_kinds, lin_slots, nf):
        """The stale factors' replacements (linearised at the estimate now) added to ``nf``;
        returns (their slots to remove, [(lin index, position in nf)]) or None."""
        if not self.stale:
            return None
        ids = sorted(self.stale)
        self.stale.clear()
        sk, runs = _slam_runs_of(lin_kinds[i][1] for i in ids)
        rows = [self.lin[i] for i in ids]
        kfs, js, ms = ({r[c] for r in rows} for c in range(3))
        # the estimates of their keys in one Values, which the factors copy their points from
        est = view.solver.calculateEstimate([X(k) for k in kfs] + [akey(j) for j in js] + [ckey(m) for m in ms])
        Xd = {k: est.atRot3(X(k)).matrix() for k in kfs}
        Ad = {j: est.atRot3(akey(j)).matrix() for j in js}
        Cd = {m: est.atRot3(ckey(m)).matrix() for m in ms}
        Xk = np.array([Xd[int(k)] for k in prob.slam_kf[sk]])
        placed = []
        for i, r, f in zip(ids, rows, gb.slam_factors(sk, Xk, Ad, Cd, runs=runs, lin_values=est)):
            placed.append((i, nf.size()))
            nf.add(f)
            r[3:] = Xd[r[0]], Ad[r[1]], Cd[r[2]]
        self.n_swapped += len(ids)
        return [lin_slots[i] for i in ids], placed

    @staticmethod
    def swapped(swap, new_idx, lin_slots) -> None:
        for i, pos in swap[1]:
            lin_slots[i] = int(new_idx[pos])

    def relinearized_all(self, est) -> None:
        """Every SLAM factor was linearised again at ``est`` (_relinearize_slam)."""
        for r in self.lin.values():
            r[3:] = est.atRot3(X(r[0])).matrix(), est.atRot3(akey(r[1])).matrix(), est.atRot3(ckey(r[2])).matrix()
        self.stale.clear()


def _slam_runs_of(groups) -> tuple[np.ndarray, np.ndarray]:
    """The samples of SLAM factors' kinds (each a tuple of samples: one factor) in one array, and
    where each factor's run starts in it (``GraphBuilder.slam_factors``' ``runs``)."""
    groups = list(groups)
    sizes = np.array([len(g) for g in groups], int)
    return np.fromiter(itertools.chain.from_iterable(groups), int), np.cumsum(sizes) - sizes


def _calibrated_inputs(prob, ks, R: np.ndarray, calibrated_used: dict) -> dict:
    """The heading factors' inputs (``GraphBuilder.mag_factors``' gate, extra_sigma, field) of
    keyframes ``ks`` at orientations R as re-linearised: the batch's (none given: final = batch)
    unless the online calibration decided one of them — its field and σ, or its refusal — the
    others then at the batch's gate on the raw field."""
    ks = list(ks)
    if not any(i in calibrated_used for i in ks):
        return {}
    p = prob.p
    gate = (np.array(prob.mag_gate(R, np.array(ks, int)), bool) if (p.mag_gate_norm or p.mag_gate_dip_rad)
            else np.ones(len(ks), bool))
    extra, field = np.zeros(len(ks)), prob.kf_mag[ks].copy()
    for j, i in enumerate(ks):
        if i in calibrated_used:
            used = calibrated_used[i]
            gate[j] = used is not None
            if used is not None:
                field[j], extra[j] = used
    return {"gate": gate, "extra_sigma": extra, "field": field}


def _isam2_relinearize(solver, gb, prob, est, lin_indices, lin_slots, aligned, n_outer, calibrated_used=None):
    """Swap every linearised factor for one linearised at the current estimate (as the batch
    solver's outer loop does), so that iSAM2's final estimate is the batch solution — the heading
    factors of the keyframes the online calibration decided kept as they were built (its field,
    σ or refusal: ``calibrated_used``, keyframe -> (field, extra σ) or None)."""
    calibrated_used = calibrated_used or {}
    if any(kind == "a" for kind, _ in lin_indices):
        # the backlog's samples held on A and C alone (online_slam_backlog_s): on their keyframes
        # again, a factor per keyframe's run as the others (final = batch); their slots removed below
        expanded = []
        for kind, g in lin_indices:
            if kind == "a":
                bounds = gb.slam_runs(np.array(g, int)).tolist() + [len(g)]
                expanded += [("s", g[s0:s1]) for s0, s1 in zip(bounds, bounds[1:])]
            else:
                expanded.append((kind, g))
        lin_indices[:] = expanded
    for _ in range(max(1, n_outer - 1)):
        K = prob.n_kf
        Rk = _rot_matrices(est, [X(i) for i in range(K)])
        groups = [g for kind, g in lin_indices if kind == "m"]  # (each a tuple of keyframes: one factor)
        sgroups = [g for kind, g in lin_indices if kind == "s"]
        sk, runs = _slam_runs_of(sgroups)
        new_f = {}
        if groups and max(map(len, groups)) == 1:
            mk = np.array([g[0] for g in groups], int)
            for g, f in zip(groups, gb.mag_factors(mk, Rk[mk], lin_values=est,
                                                   **_calibrated_inputs(prob, mk.tolist(), Rk[mk], calibrated_used))):
                new_f[("m", g)] = f
        else:  # the stacked rows, three keyframes a factor as they joined
            for g in groups:
                new_f[("m", g)], = gb.mag_factors(list(g), Rk[list(g)], stacked=True, lin_values=est,
                                                  **_calibrated_inputs(prob, g, Rk[list(g)], calibrated_used))
        if sk.size and aligned:
            prob.slam_dR_from_bias(_bias_per_kf(est, prob))
            As = {int(j): est.atRot3(akey(int(j))).matrix() for j in np.unique(prob.slam_drift_key[sk])}
            Cs = {int(m): est.atRot3(ckey(int(m))).matrix() for m in np.unique(prob.slam_mount_key[sk])}
            for g, f in zip(sgroups, gb.slam_factors(sk, Rk[prob.slam_kf[sk]], As, Cs, runs=runs, lin_values=est)):
                new_f[("s", g)] = f
        nf = gtsam.NonlinearFactorGraph()
        for kind in lin_indices:
            nf.add(new_f[kind])
        res = solver.update(nf, gtsam.Values(), lin_slots)
        new_idx = list(res.getNewFactorsIndices())
        lin_slots[:] = new_idx
        for _ in range(2):
            solver.update()
        est = solver.calculateEstimate()
    return est
