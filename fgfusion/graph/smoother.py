"""The attitude factor graph and its three solvers behind one call, :func:`smooth`.

Variables: ``X_k`` (Rot3, IMU body -> nav) at keyframes placed by time (``keyframe_rate_hz``,
default 10 Hz) or every ``keyframe_every`` IMU samples;
gyro bias keys ``B_j`` (a random walk, one key per ``bias_every_s``, or one constant key);
``A = R_nav_slam`` and ``C = R_imu_cam`` (Rot3) when a SLAM stream is used.
Factors: ``AHRSFactor`` (gyro preintegration) between consecutive keyframes; bias
``BetweenFactorPoint3``; gravity direction ``AttitudeFactorRot3`` (Huber; σ grows with ||f| − g|);
heading-only magnetometer and SLAM orientation factors, linearised (factors.py) and re-linearised
by the batch solver's outer loop; loose priors on the first bias (the rest-window mean) and on
A and C (their hand-eye initial guesses); a heading prior on X_0 when nothing else observes
heading (no magnetometer: the heading is then *free*, fixed by that prior, and reported so).

Measurements that arrive between keyframes are moved to the keyframe with the gyro: the
accelerometer and magnetometer samples of the interval (t_{k-1}, t_k] are rotated into X_k's
frame and averaged (causal), a SLAM sample at t_s in [t_k, t_{k+1}) is attached to X_k through
the gyro rotation δR from t_k to t_s.

Output at the IMU rate: between keyframes the bias-corrected gyro is integrated from the keyframe
(exact step, thesis 3.24–3.30); the 3×3 covariance (right perturbation, rad²) is the keyframe's,
propagated with the gyro noise.

The rooms: ``problem.py`` (:class:`~fgfusion.graph.problem.Problem`, the per-sequence
preprocessing every solver shares), ``builder.py`` (the factors and the variables' keys),
``batch.py`` (Levenberg–Marquardt), ``online.py`` (iSAM2 and fixed-lag), and this module
(the modes behind :func:`smooth` and the IMU-rate output).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from gtsam.symbol_shorthand import B, X

from .. import rotations as rot
from .. import sequence_setup
from ..fingerprints import ContentCache
from ..types import OrientationTrack, Sequence
from .batch import _batch, _marginals
from .builder import KEY_A, KEY_C, _bias_per_kf, _inclination, _rot_matrices, akey, ckey, imu_rate
from .iron_joint import theta_to_calibration
from .iron_online import to_nav_frame
from .online import _online
from .params import Characterisation, SmootherParams, default_lookahead_s, windowed_mode
from .problem import Problem

log = logging.getLogger(__name__)

__all__ = ["MODES", "SmootherResult", "smooth"]


@dataclass
class SmootherResult:
    """Everything :func:`smooth` estimated. ``track`` is what the bench methods return."""

    track: OrientationTrack
    mode: str
    keyframe_t: np.ndarray
    keyframe_quat_wxyz: np.ndarray          # as reported by the mode (batch: smoothed; online: causal)
    keyframe_cov: np.ndarray | None
    keyframe_bias_rad_s: np.ndarray
    final_keyframe_quat_wxyz: np.ndarray    # the solver's final estimate of every keyframe
    final_bias_rad_s: np.ndarray            # final estimate per keyframe
    q_nav_slam_wxyz: np.ndarray | None      # final estimates of the alignment rotations
    q_imu_cam_wxyz: np.ndarray | None
    # covariances of the alignment (q_nav_slam, q_imu_cam) and fg-batch's last bias key; the online
    # modes' a Mapping computed when first read (online.FinalMarginals: ~4 % of a run the bench's
    # rows never pay), which holds the finished iSAM2 solver until then — 6.5 MB on sim:thesis,
    # 16.9 MB on EuRoC camera run 1, ~70 % of a kept result: read it before keeping many results
    align_cov: dict = field(default_factory=dict)
    mag_inclination_rad: float | None = None
    mag_declination_rad: float | None = None
    heading_free: bool = False
    characterisation: Characterisation | None = None
    # the parameters as used: every profile default filled in (``profile`` is "sim" or "real"),
    # and the per-sequence choices (aiding rate, rest window, declination, look-ahead, updates)
    params: SmootherParams | None = None
    # the magnetometer calibration the field had: {"applied": "estimated" | "file" | "none", ...}
    # with the estimate's hard_iron_uT, soft_iron, sigma (b, S: fgfusion.magnetometer.model.PARAM_NAMES) and cov
    mag_calibration: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


MODES = ("batch", "isam2", "fixed_lag")
# the bench methods' names (and "fixed-lag") are accepted for the modes
MODE_ALIASES = {"fg-batch": "batch", "fg-isam2": "isam2", "fg-fixed-lag": "fixed_lag", "fixed-lag": "fixed_lag"}


def mode_params(sequence: Sequence, params: SmootherParams, mode: str) -> tuple[SmootherParams, float | None, float | None]:
    """(params as the mode uses them, its look-ahead (s; None: batch), the online preparation's
    rest window (s) or None): shared by :func:`smooth` and the live graph
    (``fgfusion.device.live_graph``)."""
    drift = params.slam_drift_rad_per_sqrt_s
    windowed = windowed_mode(mode, params)
    if windowed and drift:
        # GTSAM 4.3's IncrementalFixedLagSmoother fails on the marginalised drift chain
        # ("Requested to eliminate a key that is not in the factors", borglab/gtsam#1752): the
        # windowed modes keep one constant C, whose marginal prior then carries the drift
        raise ValueError(f"slam_drift_rad_per_sqrt_s: the {mode} mode (a fixed-lag window) supports "
                         f"no SLAM drift chain (GTSAM #1752); leave it unset or 0, got {drift}")
    prep_s, changes = None, {}
    if mode != "batch":
        # the rest window as an online method knows it, decided on a prefix (its preparation; no
        # profile default: the field as given)
        changes["rest_s"], prep_s = sequence_setup.rest_preparation(sequence, params.rest_s)
    # the profile's and the mode's defaults (params.SLAM_DRIFT_DEFAULT, SLAM_HEADING_WALK_DEFAULT),
    # with the rest window in the same copy
    params = params.resolved(sequence, online=mode != "batch", windowed=windowed, **changes)
    look = None
    if mode == "isam2":
        look = 0.0
    elif mode == "fixed_lag":
        look = default_lookahead_s(params.lag_s) if params.lookahead_s is None else params.lookahead_s
    return params, look, prep_s


def smooth(sequence: Sequence, params: SmootherParams | dict | None = None, mode: str = "batch",
           cache: ContentCache | None = None) -> SmootherResult:
    """Estimate the orientation of ``sequence`` with the attitude factor graph.

    ``mode``: ``"batch"`` (Levenberg–Marquardt over the whole sequence, METIS ordering, with the
    linearised factors re-linearised ``n_outer`` times), ``"isam2"`` (incremental, each keyframe as
    first solved: causal) or ``"fixed_lag"`` (each keyframe once it leaves the ``lag_s`` window);
    the bench names ``"fg-batch"``, ``"fg-isam2"``, ``"fg-fixed-lag"`` (and ``"fixed-lag"``) too.
    The windowed modes (fixed-lag, iSAM2 with ``isam2_history_s``) keep one constant camera mount:
    they refuse ``slam_drift_rad_per_sqrt_s > 0`` (unset, it is 0 there).
    Returns a :class:`SmootherResult` whose ``track`` is at the IMU time stamps in the sequence's
    navigation frame, with covariance (right perturbation, rad²) and extras ``gyro_bias`` (rad/s),
    ``q_nav_slam_wxyz``, ``q_imu_cam_wxyz`` (per sample, the estimate as known then), and flags.
    ``cache``: the caller's :class:`~fgfusion.fingerprints.ContentCache` (the bench's, one per run):
    what every mode computes alike from the same recording — the magnetometer's delay estimate
    (``mag_delay_s="estimate"``), the SLAM stream's preparation (fg-isam2 and fg-fixed-lag's causal
    one alike; fg-batch's its own) — is computed once per recording and reused (content-keyed;
    ``info["mag_delay_reused"]``, ``info["slam_preparation_reused"]`` say so, and
    ``info["slam_preparation_cpu_s"]`` what the preparation cost in this run).
    """
    mode = MODE_ALIASES.get(mode, mode)
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES + tuple(MODE_ALIASES))}, got {mode!r}")
    if params is None:
        params = SmootherParams()
    elif isinstance(params, dict):
        params = SmootherParams.from_options(**params)
    timings: dict = {}
    t0 = time.perf_counter()
    params, look, prep_s = mode_params(sequence, params, mode)
    prob = Problem(sequence, params, lookahead_s=look, cache=cache, mode=mode)
    timings["prepare_s"] = time.perf_counter() - t0
    K = prob.n_kf
    A_hist = C_hist = None
    if mode == "batch":
        out = _batch(prob, timings)
        if params.mag_calibration != "off" and prob.use_mag:
            from .iron_joint import joint_solve  # hard and soft iron with the attitudes
            out = joint_solve(prob, out, timings)
        values, graph = out["values"], out["graph"]
        Rk = _rot_matrices(values, [X(k) for k in range(K)])
        bias_k = _bias_per_kf(values, prob)
        cov_k = None
        align_cov = {}
        t1 = time.perf_counter()
        if params.covariance:
            keys = [X(k) for k in range(K)]
            extra = [KEY_A, KEY_C] if out["use_slam"] else []
            iron_key = [out["iron_model"].key] if "iron_model" in out else []  # its reported knot
            covs = _marginals(graph, values, keys + extra + iron_key + [B(int(prob.bias_of_kf[-1]))],
                                         out.get("ordering"))
            cov_k = np.array(covs[:K])
            if extra:
                align_cov = {"q_nav_slam": covs[K], "q_imu_cam": covs[K + 1]}
            if iron_key:
                _iron_sigma(out["iron"], np.asarray(values.atVector(iron_key[0])), covs[K + len(extra)])
            align_cov["gyro_bias_last"] = covs[-1]
        timings["covariance_s"] = time.perf_counter() - t1
        final_R, final_b = Rk, bias_k
        qA = rot.from_matrix(values.atRot3(KEY_A).matrix()) if out["use_slam"] else None
        qC = rot.from_matrix(values.atRot3(KEY_C).matrix()) if out["use_slam"] else None
        if qA is not None:
            A_hist, C_hist = np.tile(qA, (K, 1)), np.tile(qC, (K, 1))
    else:
        out = _online(prob, mode, timings)
        Rk, cov_k, bias_k = out["rec_R"], out["rec_cov"], out["rec_b"]
        final_R, final_b = out["final_R"], out["final_b"]
        values = out["values"]
        align_cov = out["align_cov"]  # (online.FinalMarginals: read from the solver when asked for)
        qA = qC = None
        if out["use_slam"]:
            # (A in the nav frame: the graph's heading frame turned back, graph/iron_online.to_nav_frame)
            qA = rot.from_matrix(to_nav_frame(values.atRot3(akey(out["c_first"])).matrix()[None],
                                              np.array([out.get("heading_turn_rad", 0.0)]))[0])
            qC = rot.from_matrix(values.atRot3(ckey(out["m_first"])).matrix())
            A_hist, C_hist = out["rec_A"], out["rec_C"]
    t1 = time.perf_counter()
    qk = rot.from_matrix(Rk)  # (the keyframes' quaternions: the IMU-rate output's and the result's)
    q, cov, bias = imu_rate(prob, qk, cov_k, bias_k)
    extras = {"gyro_bias": bias, "heading_free": np.full(len(q), out["heading_free"])}
    if A_hist is not None:
        k_of = prob.kf_of_sample
        extras["q_nav_slam_wxyz"] = A_hist[k_of]
        extras["q_imu_cam_wxyz"] = C_hist[k_of]
    incl = _inclination(prob, final_R)
    if incl is not None:
        extras["mag_inclination_rad"] = np.full(len(q), incl)
    track = OrientationTrack(prob.t, q, cov=cov, frame=sequence.nav_frame, extras=extras,
                             name={"batch": "fg-batch", "isam2": "fg-isam2", "fixed_lag": "fg-fixed-lag"}[mode],
                             backend="GTSAM")
    if mode == "batch":
        track.lookahead_s = np.inf
    else:
        track.lookahead_s = estimate_lookahead_s(prob, mode, int(out["info"]["update_every"]))
        track.preparation_s = prep_s
    track.causal = track.lookahead_s == 0.0
    if prob.use_slam:
        # for reports: what the SLAM stream was found to be (the bench row's "slam:" line)
        al = prob.slam_alignment
        if qA is not None:
            al = replace(al, q_nav_slam_wxyz=qA, q_imu_cam_wxyz=qC, world_to_nav="graph variable")
        else:
            al = replace(al, world_to_nav="not used")
        track.alignment = al
    timings["output_s"] = time.perf_counter() - t1
    timings["total_s"] = time.perf_counter() - t0
    mag_cal = _mag_calibration_used(sequence, prob, out)
    if mode != "batch":
        _warn_uncalibrated_online(track.name, sequence, prob, mag_cal)
    track.mag_calibration = mag_cal  # for the bench row (its "mag calibration" column)
    info = {**out["info"], "mag_calibration": mag_cal}
    if prob.mag_delay_reused is not None:
        info["mag_delay_reused"] = prob.mag_delay_reused
    if prob.slam_preparation_reused is not None:
        info["slam_preparation_reused"] = prob.slam_preparation_reused
    if prob.use_slam:
        info["slam_preparation_cpu_s"] = prob.slam_preparation_cpu_s
    info["slam_regime"] = asdict(prob.slam_regime)  # (the camera-rate regime: whether, why, its values)
    return SmootherResult(
        track=track, mode=mode, keyframe_t=prob.kf_t, keyframe_quat_wxyz=qk,
        keyframe_cov=cov_k, keyframe_bias_rad_s=bias_k,
        final_keyframe_quat_wxyz=qk.copy() if final_R is Rk else rot.from_matrix(final_R),
        final_bias_rad_s=final_b, q_nav_slam_wxyz=qA, q_imu_cam_wxyz=qC, align_cov=align_cov,
        mag_inclination_rad=incl, mag_declination_rad=prob.decl, heading_free=out["heading_free"],
        characterisation=prob.char, timings=timings, info=info, params=_used_params(prob, mode, out["info"]),
        mag_calibration=mag_cal)


def _iron_sigma(info: dict, theta: np.ndarray, cov_theta: np.ndarray) -> None:
    """The estimated calibration's covariance and σ (b, S's six entries: the order of
    fgfusion.magnetometer.model.PARAM_NAMES) from θ's marginal, into ``info``."""
    _, _, cov = theta_to_calibration(theta, cov_theta)
    info["cov"] = cov.tolist()
    info["sigma"] = np.sqrt(np.maximum(np.diag(cov), 0.0)).tolist()


def _mag_calibration_used(sequence: Sequence, prob: Problem, out: dict) -> dict:
    """What calibration the magnetometer's field had: "estimated" (by this solve, with its values
    and σ; "estimated online": by the online modes' causal calibration, graph/iron_online.OnlineIron, its last values
    and σ), "file" (applied at load: ``mag_calib=``; "given": by fgfusion.magnetometer.model.apply_to_sequence),
    or "none"."""
    est = out.get("iron")
    if est is not None and est.get("applied") in ("estimated", "estimated online"):
        return est
    meta = (sequence.meta or {}).get("mag_calibration")
    if meta:
        return {**meta, **({"estimate_refused": est} if est else {})}
    base = {"applied": "none"}
    if not prob.use_mag:
        base["reason"] = "no magnetometer used"
    return {**base, **(est or {})}


def uncalibrated_online_warning(seq_name: str, method: str, imu, measured: np.ndarray,
                                online_calibration: bool = True) -> tuple[str | None, float]:
    """The warning of an online mode that used a magnetometer whose norm varies over the motion as
    an iron's does (the batch's rule: :func:`fgfusion.magnetometer.model.worth_trying`, over the
    moving ``measured`` samples of ``imu``) with no calibration given and none estimated online that
    pays — a disturbed room (refused where the supervisor sees it), or an iron the online
    calibration could not calibrate (graph/iron_online.OnlineIron: it calibrates an iron on the board from
    the start once the board has turned enough, the Earth's field unknown); None where the norm is
    constant. With the norm spread (%). ``online_calibration``: whether the online calibration ran
    (``online_mag_calibration="auto"``; else the text says it was off). The offline modes' end (:func:`_warn_uncalibrated_online`) and the live graph's, from
    what has arrived (fgfusion.device.live_graph), say the same."""
    from ..magnetometer import model, regimes
    spread = regimes.moving_norm_spread_pct(imu, measured)
    if not model.worth_trying(spread):
        return None, spread
    why = ("an iron on the board the online calibration could not calibrate (too little turning so far)"
           if online_calibration else "an iron on the board (the online calibration is off: online_mag_calibration)")
    return (f"{seq_name}: {method}: the magnetometer's norm varies by {spread:.1f} % over the motion and "
            "no calibration was given or estimated online that pays: a disturbed room (refused where the "
            f"supervisor sees it) or {why}: then the heading is off by up to tens of degrees. Calibrate the "
            "magnetometer (`fgfusion calibrate --mag`, then `--mag-calib FILE`), or run fg-batch, which "
            "estimates the iron jointly"), spread


def _warn_uncalibrated_online(name: str, sequence: Sequence, prob: Problem, mag_cal: dict) -> None:
    """:func:`uncalibrated_online_warning` for an online run, at its end: said in the log and in
    ``mag_calibration["warning"]`` (a diagnostic of the whole run, not an input of the estimate)."""
    if not prob.use_mag or mag_cal.get("applied") != "none":
        return
    text, spread = uncalibrated_online_warning(sequence.name, name, sequence.imu, prob.mag_measured,
                                               prob.p.online_mag_calibration == "auto")
    if text is None:
        return
    log.warning(text)
    mag_cal["warning"] = text
    mag_cal["raw_norm_spread_pct"] = spread


def estimate_lookahead_s(prob: Problem, mode: str, every: int) -> float:
    """How far past t an online mode's estimate at t reads: iSAM2 none (it solves every
    ``update_every`` keyframes and predicts the keyframes between with the gyro); fixed-lag a
    keyframe at the first update more than ``lag_s`` after it (the update's samples end at its
    keyframe; updates every ``update_every`` keyframes), and an IMU-rate sample from the keyframe
    before it."""
    if mode == "fixed_lag":
        dt_kf = float(np.median(np.diff(prob.kf_t))) if prob.n_kf > 1 else 0.1
        return float(prob.p.lag_s + (every + 1) * dt_kf)
    return 0.0


def _used_params(prob: Problem, mode: str, info: dict) -> SmootherParams:
    """``prob.p`` (the profile's defaults already resolved) with the choices made per sequence (the
    camera-rate regime's values among them: params.SlamRegime.as_params)."""
    p = prob.p
    used = dict(aiding_every=int(prob.aid_every), rest_s=float(prob.char.window_s),
                **prob.slam_regime.as_params(online=mode != "batch"))
    if prob.use_mag:
        used["mag_declination_rad"] = float(prob.decl)
    if mode == "fixed_lag":
        used["lookahead_s"] = float(prob.lookahead_s)
    if mode != "batch" and "update_every" in info:
        used["update_every"] = int(info["update_every"])
    return replace(p, **used)
