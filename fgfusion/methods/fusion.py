"""Bench methods of the thesis's fusion models (``slam``, ``fuse-*``): SI sequences in, tracks out.

Pipeline per call (docs/thesis-reproduction.md explains each choice):

1. the AHRS EKF on the sequence (``ahrs-ekf``'s inputs and parameters, thesis units);
2. the SLAM stream (``sequence.slam`` or ``slam=`` a trajectory file / track) aligned to the
   navigation frame (:mod:`fgfusion.alignment`): ``q_nav_slam`` and — unless
   ``camera_to_imu="known"`` — ``q_imu_cam`` fitted over an initial window against the AHRS
   estimate; ``align=False`` skips the world alignment (the SLAM's world taken as the navigation
   frame, the thesis's set-up and its stated failure; the camera mount is still handled);
3. the SLAM's Euler angles as a measurement, with two noise models: ``R_meas`` (the
   measurement-fusion models) from the SLAM's statistics at rest (T5.1 style), ``R_track`` (the
   track-to-track models) from the SLAM's reported covariance through the Euler-angle Jacobian;
4. synchronisation onto the IMU time line: ``sync="hold"`` (the thesis's zero-order hold) or
   ``"own-time"``; a SLAM sample older than ``lost_after_s`` counts as tracking lost;
5. :func:`kalman_baseline.fusion.run_fusion`.
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

from .. import rotations as rot
from .. import sequence_setup
from ..alignment import (  # noqa: F401
    Alignment,
    align,
    apply_alignment,
    gyro_track,
    resolve_camera_to_imu,
    resolve_gravity,
    resolve_time_offset,
)
from ..fingerprints import ContentCache, Unhashable, content_digest
from ..metrics import resample
from ..types import OrientationTrack, Sequence
from .baseline import unlevel

log = logging.getLogger(__name__)

__all__ = ["run_slam", "run_fuse_augmented", "run_fuse_mmse", "run_fuse_t2t", "run_fuse_t2t_exact",
           "run_fuse_convex", "run_fuse_mtf", "prepare", "FusionInputs"]

DEG = np.pi / 180.0
# T5.1: the thesis's SLAM angle σ at rest (°), for slam_noise="thesis"
THESIS_SLAM_SIGMA_DEG = (0.1788, 0.1247, 0.0427)


# ------------------------------------------------------------------------------------------------
# the AHRS side (thesis units)

AHRS_KINDS = ("auto", "faithful", "robust")


# a SLAM sample held for longer than this goes stale (the thesis held a camera-rate SLAM, ch. 5;
# a keyframe-rate stream, ~1 Hz, held with its rest noise pulls the fusion to a lagging pose)
HOLD_MAX_INTERVAL_S = 0.2


# the SLAM measurement σ floor when no rest window characterises it, as a fraction of the AHRS's own
# inclinometer σ (prepare; issue 31: decided on the dev runs, EuRoC keyframe runs 0-4 and camera-rate
# run 1, where the robust AHRS's 5° makes it the 1.5° fixed before; on fr2/desk, whose AHRS is the
# thesis's with a 0.16° inclinometer, the fixed 1.5° made every model follow the AHRS: 1.58 -> 2.39°)
SLAM_SIGMA_FLOOR_OF_AHRS = 0.3


def resolve_sync(slam_nav: OrientationTrack, sync: str, rest: bool = True) -> tuple[str, str]:
    """``sync`` ("auto" | "hold" | "own-time") -> (the schedule, how it was chosen). "auto": the
    thesis's set-up — a SLAM characterised at rest (``rest``: its R from the rest statistics,
    T5.1) reporting at least every :data:`HOLD_MAX_INTERVAL_S` (median interval of its valid
    samples) — gets the thesis's zero-order hold; anything else each sample once at its own time
    (a held sample is a repeated measurement and lags the motion: on EuRoC's 20 Hz VI-SLAM the
    hold cost every model 0.05-0.2°)."""
    if sync != "auto":
        return sync, "given"
    tv = slam_nav.t[slam_nav.valid]
    dt = float(np.median(np.diff(tv))) if len(tv) > 1 else 0.0
    if dt > HOLD_MAX_INTERVAL_S:
        return "own-time", f"auto: SLAM every {dt:.2f} s"
    if not rest:
        return "own-time", f"auto: SLAM every {dt:.2f} s, no rest window"
    return "hold", f"auto: SLAM every {dt:.2f} s"


HEADING_KINDS = ("auto", "gyro", "faithful")
TRACK_MODELS = ("t2t", "t2t-exact", "convex")  # an AHRS filter of its own, fused with the SLAM's


def resolve_heading(sequence: Sequence, heading: str, model: str, params) -> tuple[np.ndarray | None, str]:
    """``heading`` ("auto" | "gyro" | "faithful") -> (the AHRS filter's heading noise per step for
    :func:`kalman_baseline.fusion.run_fusion`, or None; how it was chosen, "" when it does not
    apply). "gyro": without a compass the AHRS's heading is its gyro integrated, and its variance
    grows as the gyro's bias uncertainty integrates (:func:`kalman_baseline.fusion.open_loop_heading_noise`),
    so 4.7–4.8 hand the heading to the SLAM; "faithful": the thesis's filters (its AHRS had a
    compass). "auto": "gyro" without a magnetometer, "faithful" with one. Only the models with an
    AHRS filter of their own (t2t, t2t-exact, convex) take it: the others' one filter is corrected
    by the SLAM's heading directly."""
    if heading not in HEADING_KINDS:
        raise ValueError(f"heading must be one of {', '.join(HEADING_KINDS)}; got {heading!r}")
    if model not in TRACK_MODELS:
        return None, ""
    kind, how = (heading, "given") if heading != "auto" else \
        (("faithful", "auto: magnetometer") if sequence.has_mag else ("gyro", "auto: no magnetometer"))
    if kind == "faithful":
        return None, f"faithful ({how})"
    from kalman_baseline import fusion as kf
    hq = kf.open_loop_heading_noise(sequence.imu.t, params)
    return hq, f"AHRS heading σ grown by its gyro ({how})"


THESIS_RHO = 0.4  # 4.10's ρ as the thesis chose it
RHO_WINDOW_S = 10.0  # the time constant of the estimated ρ's running means (fuse-t2t, rho="estimate")


def resolve_rho(sequence: Sequence, rho, model: str, inp) -> tuple[object, str]:
    """``rho`` ("auto" | "estimate" | a number) -> (4.10's ρ for
    :func:`kalman_baseline.fusion.run_fusion`: a number, or for "estimate" a function of t2t's two
    filters' tracks, which run_fusion runs once for it and the fusion both; how it was chosen, ""
    when the model has none). "estimate": matched causally on the two tracks' difference
    (:func:`kalman_baseline.fusion.matched_rho`, running means over :data:`RHO_WINDOW_S`) — not
    the thesis's. "auto": the thesis's 0.4 with a magnetometer (the thesis's sensors, for which it
    chose it), "estimate" without (on EuRoC's flight with a real VI-SLAM the two tracks differ by
    10–25× what P1 + P2 allow, so no positive correlation is supported: ρ̂ = 0, and the fixed 0.4
    put fuse-t2t above the SLAM alone at camera rate, issue 31)."""
    if model != "t2t":
        return THESIS_RHO, ""  # not used by the other models
    if isinstance(rho, bool) or not (isinstance(rho, int | float) or rho in ("auto", "estimate")):
        raise ValueError(f"rho must be 'auto', 'estimate' or a number in [-1, 1]; got {rho!r}")
    if not isinstance(rho, str):
        return float(rho), f"{float(rho):g} (given)"
    kind, how = (rho, "given") if rho == "estimate" else \
        (("thesis", "auto: magnetometer") if sequence.has_mag else ("estimate", "auto: no magnetometer"))
    if kind == "thesis":
        return THESIS_RHO, f"{THESIS_RHO:g}, the thesis's ({how})"
    from kalman_baseline import fusion as kf
    t = sequence.imu.t
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    used = inp.schedule.index >= 0
    # a function of t2t's two filters' tracks: run_fusion runs them once for ρ and the fusion both
    return (lambda track1, track2: kf.matched_rho(track1, track2, used, RHO_WINDOW_S / dt)), f"estimated ({how})"


def _rho_summary(rho: np.ndarray, used: np.ndarray) -> str:
    """The estimated ρ per step, for the ``slam:`` line: its median and share above 0 from the
    first SLAM update on."""
    tail = rho[np.flatnonzero(used)[0]:] if used.any() else rho
    return f"median {np.median(tail):.2f}, {100 * np.mean(tail > 0):.0f} % of the steps above 0"


def resolve_ahrs(sequence: Sequence, ahrs: str) -> tuple[str, str]:
    """``ahrs`` ("auto" | "faithful" | "robust") -> (the filter, how it was chosen). "auto": the
    thesis's own filter where the thesis's sensors exist (a magnetometer: its compass measures the
    heading), ``ahrs-ekf-robust``'s settings where not (without a compass the faithful filter's
    bias states run away in real motion: EuRoC's flight, issue 23.13)."""
    if ahrs not in AHRS_KINDS:
        raise ValueError(f"ahrs must be one of {', '.join(AHRS_KINDS)}; got {ahrs!r}")
    if ahrs != "auto":
        return ahrs, "given"
    return ("faithful", "auto: magnetometer") if sequence.has_mag else ("robust", "auto: no magnetometer")


def _ahrs_inputs(sequence: Sequence, acc_offset: str = "auto", r_sigma_deg=None, ahrs: str = "faithful") -> dict:
    """gyro °/s, dt, inclinometer+compass angles and the EKF parameters exactly as ``ahrs-ekf``
    (``ahrs="faithful"``) or ``ahrs-ekf-robust`` (``"robust"``) builds them (its adapter's
    :func:`~fgfusion.methods.baseline.thesis_inputs`), so that the fusion's AHRS filter is the same
    filter (checked in ``tests/test_fusion_methods.py``)."""
    from .baseline import ROBUST, thesis_inputs
    if ahrs not in ("faithful", "robust"):
        raise ValueError(f"ahrs must be 'faithful' or 'robust' here (resolve_ahrs first); got {ahrs!r}")
    opts = dict(ROBUST) if ahrs == "robust" else {}
    opts["acc_offset"] = acc_offset
    if r_sigma_deg is not None or ahrs == "faithful":
        opts["r_sigma_deg"] = r_sigma_deg
    a = thesis_inputs(sequence, **opts)
    cal = a.get("calibration")
    if ahrs == "robust" and cal and cal.get("rest_s") and cal.get("rate_hz"):
        # the robust filter starts from the rest's bias (init_bias="rest"): its prior σ is that
        # mean's standard error, σ_gyro/√N, not ahrs-ekf-robust's loose 10 °/s. Without a compass
        # the vertical bias is observed only through tilt, i.e. through accelerations read as tilt
        # in motion: with the loose prior it ran away (EuRoC V1_01: 1.8 -> 24 °/s over the
        # flight) and took the heading between SLAM samples with it (issue 31)
        n = max(1.0, float(cal["rest_s"]) * float(cal["rate_hz"]))
        b0 = float(np.max(np.asarray(cal["gyro_sigma_deg_s"], dtype=float))) / np.sqrt(n)
        P0 = np.array(a["params"].P0, dtype=float)
        P0[:3, :3] = np.eye(3) * b0**2
        a = dict(a, params=a["params"].replace(P0=P0), bias_sigma0_deg_s=b0)
    return a


# ------------------------------------------------------------------------------------------------
# the SLAM side

class FusionInputs:
    """Everything the fusion loop needs, plus what was estimated on the way (for reports)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _slam_track(sequence: Sequence, slam) -> OrientationTrack:
    if slam is None:
        if sequence.slam is None:
            raise ValueError(f"{sequence.name}: no SLAM stream (sequence.slam is None); pass slam=FILE")
        return sequence.slam
    if isinstance(slam, OrientationTrack):
        return slam
    from ..io.trajectory import read_trajectory
    return read_trajectory(Path(slam), frame="slam")


def _euler_track(q: np.ndarray) -> np.ndarray:
    from kalman_baseline import quaternion as qm
    return qm.euler(np.asarray(q, dtype=float).reshape(-1, 4))


def _rest_euler_cov(t_slam, z, t0, rest_s) -> np.ndarray | None:
    m = (t_slam >= t0) & (t_slam < t0 + rest_s)
    if m.sum() < 10:
        return None
    d = z[m].copy()
    c = np.arctan2(np.mean(np.sin(d[:, 2])), np.mean(np.cos(d[:, 2])))
    d[:, 2] = rot.wrap_angle(d[:, 2] - c)
    return np.diag(d.var(axis=0))


def _jitter_euler_cov(z: np.ndarray) -> np.ndarray:
    """No rest: the white jitter's variance from second differences, robustly
    (``var(Δ²z) = 6σ²`` for white noise; the MAD ignores the motion's larger curvature)."""
    dd = rot.wrap_angle(np.diff(np.unwrap(z, axis=0), n=2, axis=0))
    s = 1.4826 * np.median(np.abs(dd - np.median(dd, axis=0)), axis=0) / np.sqrt(6.0)
    return np.diag(np.maximum(s, 1e-6) ** 2)


HEADING_WINDOW_NO_MAG_S = 10.0


# ------------------------------------------------------------------------------------------------
# the shared preparation: computed once per sequence and configuration

def _prep_key(sequence: Sequence, options: dict) -> str | None:
    """Everything :func:`_prepare_core` reads: the IMU and SLAM samples, the sequence's frame,
    meta data and camera mount, and every option (:func:`fgfusion.fingerprints.content_digest`,
    strict); None when one of them cannot be fingerprinted."""
    cam = sequence.camera
    try:
        # a trajectory file named by ``slam=``: its content is part of the key (through Path)
        return content_digest([sequence.imu, sequence.slam, sequence.nav_frame, sequence.meta,
                               None if cam is None else [cam.q_imu_cam_wxyz, cam.p_imu_cam],
                               {k: Path(v) if k == "slam" and isinstance(v, str) else v for k, v in options.items()}],
                              strict=True)
    except (Unhashable, OSError) as exc:
        log.debug("%s: preparation not cached (%s)", sequence.name, exc)
        return None


def _frozen(obj):
    """A cached result made read-only (arrays, also inside dicts and tracks): a caller that writes
    into one fails instead of changing what the next method receives."""
    if isinstance(obj, np.ndarray):
        v = obj.view()
        v.flags.writeable = False
        return v
    if isinstance(obj, dict):
        return {k: _frozen(v) for k, v in obj.items()}
    if isinstance(obj, OrientationTrack):
        for f in ("t", "quat_wxyz", "cov", "valid"):
            a = getattr(obj, f)
            if isinstance(a, np.ndarray):
                a.flags.writeable = False
        return obj
    return obj


def _prepare_shared(sequence: Sequence, cache: ContentCache | None, **options) -> dict:
    """:func:`_prepare_core` once per sequence and configuration (``options`` = its keywords) in
    ``cache`` (the caller's: the bench owns one per run, so the ``slam`` row and the six
    ``fuse-*`` rows share one AHRS pass, hand-eye, world fit, clock-offset search and failure
    check; None: computed). The key is a hash of every sample and option the preparation reads
    (:func:`_prep_key`), so a changed sample or option is a new entry, never a stale reuse; the
    cached arrays are read-only and each caller gets its own alignment (deep-immutable)."""
    key = None if cache is None else _prep_key(sequence, options)
    if key is not None:
        core = cache.get(key)
        if core is not None:
            log.debug("%s: SLAM preparation reused", sequence.name)
            return dict(core, alignment=replace(core["alignment"]))
    core = _prepare_core(sequence, **options)
    if key is not None:
        core = {k: (v if k in ("ahrs_inputs", "alignment") else _frozen(v)) for k, v in core.items()}
        core["ahrs_inputs"] = {k: _frozen(v) if isinstance(v, np.ndarray) else v
                               for k, v in core["ahrs_inputs"].items()}
        core["measurements"] = {}  # prepare's, per noise and synchronisation options
        cache.put(key, core)
        core = dict(core, alignment=replace(core["alignment"]))
    return core


def _prepare_core(sequence: Sequence, *, align_world: bool, align_window_s, camera_to_imu: str, slam,
                  acc_offset: str, ahrs_r_sigma_deg, time_offset, gravity: str, failures: bool,
                  ahrs: str) -> dict:
    """The expensive, noise-model-free part of :func:`prepare`: the AHRS pass and the SLAM stream
    aligned to NED (the steps 1-2 of the module doc)."""
    from kalman_baseline import ahrs_ekf

    a_kind = ahrs
    a = _ahrs_inputs(sequence, acc_offset, ahrs_r_sigma_deg, ahrs)
    ahrs = ahrs_ekf.run(a["gyr_deg_s"], a["dt"], a["z"], a["params"])
    t = sequence.imu.t
    # The thesis's filters work in NED (their Euler measurements are NED's), whatever the sequence's
    # frame: the SLAM is aligned to NED here and the outputs are converted at the boundary
    # (_track, run_slam), as run_ahrs_ekf converts its own.
    # a tilted mount runs the filter in a levelled body frame b' (baseline._level_mount): the
    # alignment is done in the sensor's body b, the fusion's measurements are in b'
    q_lb = a.get("q_level_body")
    q_ref, cov_ref = unlevel(ahrs["quat"], ahrs["rot_cov"], q_lb)
    ref = OrientationTrack(t, rot.normalize(q_ref), 0.5 * (cov_ref + np.swapaxes(cov_ref, 1, 2)), "NED",
                           name="ahrs-ekf")

    track = _slam_track(sequence, slam)
    q_ic, how, fallback = resolve_camera_to_imu(sequence, camera_to_imu)
    offset = resolve_time_offset(sequence, time_offset)
    if align_world or q_ic is None or offset == "auto" or failures:
        # the hand-eye's relative rotations from the bias-corrected gyro (rest mean, else the
        # AHRS's final bias estimate), the world fit against the AHRS estimate
        cal = a.get("calibration")
        bias = np.asarray(cal["gyro_bias_rad_s"]) if cal else np.radians(ahrs["bias_deg_s"][-1])
        if q_lb is not None:  # the filter's (and its characterisation's) bias is in b'
            bias = rot.rotate(rot.conj(q_lb), bias)
        rel = gyro_track(t, sequence.imu.gyr, bias, sequence.nav_frame,
                         interval=sequence_setup.gyro_interval(sequence))
        # without a magnetometer the AHRS's heading drifts with the gyro: fit the SLAM world's
        # heading on the first seconds only (the heading itself is a gauge freedom then)
        world_ref = ref
        if not sequence.has_mag and len(track):
            # the AHRS's heading has no reference and its bias estimate can run away in strong
            # motion: fit the world against its attitude at the SLAM's first sample carried on by
            # the bias-corrected gyro (the tilt comes from the SLAM when its world is gravity-aligned)
            t_s0 = float(np.clip(track.t[track.valid][0] if track.valid.any() else track.t[0], t[0], t[-1]))
            q0 = resample(ref, np.array([t_s0]))[0][0]
            g0 = resample(rel, np.array([t_s0]))[0][0]
            world_ref = OrientationTrack(t, rot.normalize(rot.mul(rot.mul(q0, rot.conj(g0)), rel.quat_wxyz)),
                                         frame="NED", name="gyro from the AHRS at the SLAM's start")
        al = align(world_ref, track, window_s=align_window_s, q_imu_cam_wxyz=q_ic, camera_to_imu=how,
                   relative_ref=rel, gravity=resolve_gravity(sequence, gravity), time_offset=offset,
                   failures=failures,
                   heading_window_s=None if sequence.has_mag else HEADING_WINDOW_NO_MAG_S,
                   fallback_q_imu_cam_wxyz=fallback)
    else:
        # nothing to fit: the camera-to-IMU rotation and the clock offset are given, no failure check
        inside = track.valid & (track.t >= t[0]) & (track.t <= t[-1])
        al = Alignment(np.array([1.0, 0.0, 0.0, 0.0]), q_ic, camera_to_imu=how,
                       time_offset_s=0.0 if offset == "none" else float(offset),
                       segment=np.where(inside, 0, -1), outlier=np.zeros(len(track), bool))
    if not align_world:
        # the thesis's set-up: the SLAM's world frame taken as the navigation frame
        al = replace(al, q_nav_slam_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), world_to_nav="identity",
                     segment_q_nav_slam_wxyz=None)
    log.info("%s: SLAM %s", sequence.name, al.summary())
    nav = apply_alignment(track, al, "NED")
    nav_level = level(nav, q_lb)

    return {"ahrs_inputs": a, "ahrs": ahrs, "alignment": al, "slam_nav": nav, "slam_nav_level": nav_level,
            "ahrs_kind": a_kind}


def _slam_measurements(sequence: Sequence, a: dict, nav: OrientationTrack, nav_level: OrientationTrack,
                       slam_noise_meas: str, slam_noise_track: str, sync: str, lost_after_s: float) -> tuple:
    """:func:`prepare`'s SLAM measurements from the shared preparation: the Euler angles, their two
    noise models (R_meas, R_track) and the synchronisation onto the IMU time line."""
    from kalman_baseline import fusion as kf
    t = sequence.imu.t
    z2 = _euler_track(nav_level.quat_wxyz)
    m = len(nav)
    # R_track: the reported covariance through the Euler Jacobian (first order)
    if slam_noise_track == "reported" and nav.cov is not None:
        R_track = kf.euler_cov_from_rotation_cov(nav_level.cov, z2[:, 0], z2[:, 1]) if m else np.zeros((0, 3, 3))
    else:
        if slam_noise_track == "reported":
            log.info("%s: the SLAM reports no covariance; the track-to-track models use its rest "
                     "statistics instead", sequence.name)
        R_track = None
    # R_meas: statistics at rest (T5.1), or second-difference jitter when there is no rest
    R_rest = _rest_euler_cov(nav.t, z2, t[0], a.get("rest_s", sequence_setup.rest_window_s(sequence)))
    how = "rest"
    if R_rest is None:
        # no rest to characterise the SLAM (the thesis's T5.1): its jitter from second
        # differences, which sees only the high-frequency part of a SLAM's error; in motion that
        # error is mostly slow (EuRoC's camera-rate VI-SLAM: 1.26° total, 0.05° per axis above
        # 4 Hz), and a 0.05° R makes every model copy the SLAM. Floored relative to the other input:
        # SLAM_SIGMA_FLOOR_OF_AHRS × the AHRS's inclinometer σ (roll, pitch), what the fusion weighs
        # the SLAM against — a fixed floor in degrees was right for one AHRS only
        floor = SLAM_SIGMA_FLOOR_OF_AHRS * float(np.sqrt(np.mean(np.diag(np.asarray(a["params"].R))[:2])))
        R_rest = np.diag(np.maximum(np.diag(_jitter_euler_cov(z2)), floor**2))
        how = (f"jitter (no rest window), σ ≥ {np.degrees(floor):.2f}° "
               f"({SLAM_SIGMA_FLOOR_OF_AHRS:g} × the AHRS's inclinometer σ)")
    R_thesis = np.diag((np.array(THESIS_SLAM_SIGMA_DEG) * DEG) ** 2)

    def pick(choice):
        if choice == "rest":
            return np.broadcast_to(R_rest, (m, 3, 3)).copy()
        if choice == "thesis":
            return np.broadcast_to(R_thesis, (m, 3, 3)).copy()
        if choice == "reported":
            return R_track if R_track is not None else np.broadcast_to(R_rest, (m, 3, 3)).copy()
        raise ValueError(f"slam noise must be 'rest', 'thesis' or 'reported', got {choice!r}")

    R_meas_all = pick(slam_noise_meas)
    R_track_all = pick(slam_noise_track)

    sync, sync_how = resolve_sync(nav, sync, rest=how == "rest")
    if sync == "hold":
        sched = kf.hold_schedule(t, nav.t, nav.valid, lost_after_s)
    elif sync == "own-time":
        sched = kf.own_time_schedule(t, nav.t, nav.valid, lost_after_s)
    else:
        raise ValueError(f"sync must be 'auto', 'hold' or 'own-time', got {sync!r}")
    return z2, R_meas_all, R_track_all, R_rest, how, sched, sync, sync_how


def prepare(sequence: Sequence, *, align_world: bool = True, align_window_s: float | None = None,
            camera_to_imu: str = "auto", sync: str = "auto", lost_after_s: float = 0.5,
            slam=None, slam_noise_meas: str = "rest", slam_noise_track: str = "reported",
            acc_offset: str = "auto", ahrs_r_sigma_deg=None, time_offset="auto", gravity: str = "auto",
            failures: bool = True, ahrs: str = "auto", cache: ContentCache | None = None) -> FusionInputs:
    """Inputs of :func:`kalman_baseline.fusion.run_fusion` for a sequence (module doc); steps 1-2
    are shared between calls with the same sequence and options in ``cache`` (the caller's, passed
    explicitly: the bench owns one per run, a parallel worker one per process; None: computed)
    (:func:`_prepare_shared`)."""
    from kalman_baseline import fusion as kf

    ahrs, ahrs_how = resolve_ahrs(sequence, ahrs)

    core = _prepare_shared(sequence, cache,
                           align_world=align_world, align_window_s=align_window_s,
                           camera_to_imu=camera_to_imu, slam=slam, acc_offset=acc_offset,
                           ahrs_r_sigma_deg=ahrs_r_sigma_deg, time_offset=time_offset, gravity=gravity,
                           failures=failures, ahrs=ahrs)
    a, ahrs, al, nav, nav_level = (core[k] for k in ("ahrs_inputs", "ahrs", "alignment", "slam_nav",
                                                     "slam_nav_level"))
    al.info["ahrs"] = f"{core['ahrs_kind']} ({ahrs_how})"
    if "bias_sigma0_deg_s" in a:
        al.info["ahrs"] += f", bias prior σ {a['bias_sigma0_deg_s']:.3f} °/s (the rest's mean)"
    # the measurements from it, once per preparation and noise / synchronisation options (kept
    # with the cached preparation: every fuse-* row of a bench shares one of two)
    memo = core.get("measurements")
    mkey = (slam_noise_meas, slam_noise_track, sync, lost_after_s)
    got = None if memo is None else memo.get(mkey)
    if got is None:
        got = _slam_measurements(sequence, a, nav, nav_level, slam_noise_meas, slam_noise_track, sync, lost_after_s)
        if memo is not None:
            z2, R_meas_all, R_track_all, R_rest, how, sched, sync, sync_how = got
            sched = kf.SlamSchedule(_frozen(sched.index), _frozen(sched.age_s))
            got = (_frozen(z2), _frozen(R_meas_all), _frozen(R_track_all), _frozen(R_rest), how, sched, sync,
                   sync_how)
            memo[mkey] = got
    z2, R_meas_all, R_track_all, R_rest, how, sched, sync, sync_how = got
    al.info["sync"] = f"{sync} ({sync_how})"
    al.info["slam_noise"] = how
    meas = kf.SlamMeasurements(z2, R_meas_all, R_track_all)
    return FusionInputs(ahrs_inputs=a, ahrs=ahrs, alignment=al, slam_nav=nav, slam=meas,
                        schedule=sched, R_rest=R_rest, R_rest_source=how, nav_frame=sequence.nav_frame)


def level(track: OrientationTrack, q_level_body: np.ndarray | None) -> OrientationTrack:
    """A body→nav track of the sensor's body b in the levelled body b' of the AHRS filter:
    ``q_nb' = q_nb ⊗ q_b'b⁻¹``, ``Σ_b' = R_b'b Σ_b R_b'bᵀ`` (inverse of baseline.unlevel)."""
    if q_level_body is None:
        return track
    q = rot.mul(track.quat_wxyz, rot.conj(q_level_body))
    cov = None
    if track.cov is not None:
        R = rot.to_matrix(q_level_body)
        cov = R @ track.cov @ R.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return OrientationTrack(track.t, rot.normalize(q), cov, track.frame, track.valid.copy(),
                            dict(track.extras), track.name, track.backend)


def _alignment_in(al: Alignment, frame: str) -> Alignment:
    """The alignment (fitted against NED) with ``q_nav_slam`` expressed in ``frame``."""
    return replace(al, q_nav_slam_wxyz=rot.frame_from_ned(al.q_nav_slam_wxyz, frame))


# ------------------------------------------------------------------------------------------------
# the methods

def _track(sequence: Sequence, out: dict, name: str, inp: FusionInputs) -> OrientationTrack:
    from kalman_baseline.ahrs_ekf import BACKEND_LABELS
    if "adaptive_sigma_deg" in out:
        inp.alignment = replace(inp.alignment, info={**inp.alignment.info,
                                                     "adaptive_sigma_deg": out["adaptive_sigma_deg"]})
    if out["cov_clipped"].any():
        log.warning("%s on %s: the fused covariance was indefinite at %d of %d steps (clipped)", name,
                    sequence.name, int(out["cov_clipped"].sum()), len(out["cov_clipped"]))
    extras = {"quat_cov_trace": out["quat_cov_trace"], "slam_used": out["slam_used"],
              "cov_clipped": out["cov_clipped"],
              "gyro_bias": np.radians(out["x"][:, :3]),
              # without a magnetometer the nav heading is the AHRS's arbitrary one (the SLAM is
              # aligned to it): a gauge freedom
              "heading_free": np.full(len(sequence.imu), sequence.imu.mag is None)}
    q, cov = unlevel(out["quat"], out["rot_cov"], inp.ahrs_inputs.get("q_level_body"))
    q = rot.frame_from_ned(q, sequence.nav_frame)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    tr = OrientationTrack(sequence.imu.t, rot.normalize(q), cov, sequence.nav_frame,
                          extras=extras, name=name, backend=BACKEND_LABELS[out["backend"]])
    tr.alignment = _alignment_in(inp.alignment, sequence.nav_frame)  # for reports (not part of the track contract)
    return tr


def _adaptive(model: str, inp: FusionInputs, out: dict, rho: float, rho_mode: str, heading_noise=None,
              iterations: int = 3) -> dict:
    """``noise="adaptive"``: the two measurement noises by covariance matching on the residuals
    (after Mehra 1972; with post-fit residuals ``r = z − h(x̂⁺)``, for which
    ``E[r rᵀ] = R − H P⁺ Hᵀ`` in a consistent filter, as in Myers & Tapley 1976):
    ``R̂ = mean(r rᵀ) + mean(H P⁺ Hᵀ)`` per axis (diagonal), for the AHRS's inclinometer/compass
    angles and for the SLAM's, starting from the faithful model and iterated ``iterations``
    times (each a whole run of the fusion). Offline, like the thesis's own characterisation; the
    SLAM's residuals are taken once per SLAM sample (at its first use under either schedule).
    Not in the thesis: its R came from rest statistics, which on real motion are far too small
    for the inclinometer (accelerations) and unrelated to a SLAM's error in motion."""
    from copy import copy

    from kalman_baseline import fusion as kf
    a = inp.ahrs_inputs
    params = copy(a["params"])
    z1 = a["z"]
    meas = inp.slam
    idx = inp.schedule.index
    first = (idx >= 0) & np.r_[True, idx[1:] != idx[:-1]]
    R1 = np.array(params.R, dtype=float)
    R2 = None
    for _ in range(iterations):
        e = _euler_track(out["quat"])
        Pe = kf.euler_cov_from_rotation_cov(out["rot_cov"], e[:, 0], e[:, 1])
        d1 = rot.wrap_angle(z1 - e)
        R1 = R1.copy()
        for i in range(3):
            ok = np.isfinite(d1[:, i])
            if ok.sum() > 10:
                R1[i, i] = np.mean(d1[ok, i] ** 2) + np.mean(Pe[ok, i, i])
        params.R = R1
        if first.sum() > 3:
            d2 = rot.wrap_angle(meas.z[idx[first]] - e[first])
            R2 = np.diag(np.mean(d2**2, axis=0) + np.mean(np.diagonal(Pe[first], axis1=1, axis2=2), axis=0))
            Rs = np.broadcast_to(R2, meas.R_meas.shape).copy()
            meas = kf.SlamMeasurements(meas.z, Rs, Rs.copy())
        out = kf.run_fusion(model, a["gyr_deg_s"], a["dt"], z1, params, meas, idx, rho=rho, rho_mode=rho_mode,
                            heading_noise=heading_noise)
    sig = lambda R: np.degrees(np.sqrt(np.diag(R))).round(3).tolist()  # noqa: E731
    log.info("adaptive noise (%s): AHRS σ %s°, SLAM σ %s°", model, sig(R1), None if R2 is None else sig(R2))
    out["adaptive_sigma_deg"] = {"ahrs": sig(R1), "slam": None if R2 is None else sig(R2)}
    return out


def _fuse(model: str, sequence: Sequence, *, default_noise: str, name: str, align: bool = True,
          align_window_s: float | None = None, sync: str = "auto", slam=None, camera_to_imu: str = "auto",
          lost_after_s: float = 0.5, slam_noise: str | None = None, acc_offset: str = "auto",
          rho: float | str = "auto", rho_mode: str = "matrix",
          ahrs_r_sigma_deg=None, time_offset="auto", gravity: str = "auto", failures: bool = True,
          noise: str = "faithful", ahrs: str = "auto", heading: str = "auto",
          cache: ContentCache | None = None) -> OrientationTrack:
    from kalman_baseline import fusion as kf
    if noise not in ("faithful", "adaptive"):
        raise ValueError(f"noise must be 'faithful' or 'adaptive', got {noise!r}")
    slam_noise = slam_noise or default_noise
    inp = prepare(sequence, align_world=align, align_window_s=align_window_s, camera_to_imu=camera_to_imu,
                  sync=sync, lost_after_s=lost_after_s, slam=slam, slam_noise_meas=slam_noise,
                  slam_noise_track=slam_noise, acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg,
                  time_offset=time_offset, gravity=gravity, failures=failures, ahrs=ahrs, cache=cache)
    a = inp.ahrs_inputs
    hq, heading_how = resolve_heading(sequence, heading, model, a["params"])
    if heading_how:
        inp.alignment.info["heading"] = heading_how
    rho, rho_how = resolve_rho(sequence, rho, model, inp)
    out = kf.run_fusion(model, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam,
                        inp.schedule.index, rho=rho, rho_mode=rho_mode, heading_noise=hq)
    if "rho" in out:  # estimated: the adaptive iterations below keep it, as the faithful filters gave it
        rho = out["rho"]
        rho_how += ": " + _rho_summary(rho, inp.schedule.index >= 0)
    if rho_how:
        inp.alignment.info["rho"] = rho_how
    if noise == "adaptive":
        out = _adaptive(model, inp, out, rho, rho_mode, hq)
    return _track(sequence, out, name, inp)


_DOC_PARAMS = """
    Parameters: ``align`` (fit the SLAM-world→nav rotation over an initial window; False = the
    thesis's set-up), ``align_window_s`` (None = the shortest initial window with rotation about
    two axes), ``camera_to_imu`` ("estimate" by hand-eye, or "known" from the sequence),
    ``sync`` ("auto": "hold" for a SLAM reporting at least every 0.2 s, "own-time" for a sparser one;
    "hold" | "own-time"), ``lost_after_s`` (a held SLAM sample older than this is
    tracking lost), ``rho`` (4.10; ``fuse-t2t`` only: "auto" — the thesis's 0.4 with a
    magnetometer, "estimate" without —, "estimate": matched causally on the two tracks' difference,
    not the thesis's; or a number; named on the ``slam:`` line), ``slam`` (a trajectory file or track instead of
    ``sequence.slam``), ``slam_noise`` ("rest" | "reported" | "thesis"; default per model),
    ``acc_offset`` (the AHRS's accelerometer-offset handling, as ``ahrs-ekf``'s option),
    ``ahrs_r_sigma_deg`` (override the AHRS's R with these σ's, °, as ``ahrs-ekf``'s ``r_sigma_deg``),
    ``time_offset`` ("auto": estimated on recordings, 0 on the simulator; "estimate"; "none";
    seconds), ``gravity`` (the world fit: "auto" — by what the source is,
    :func:`fgfusion.alignment.resolve_gravity` — | "aligned" | "free"), ``failures`` (detect SLAM
    re-initialisations and bad poses), ``noise`` ("faithful" | "adaptive": covariance matching of
    both measurement noises, not the thesis's), ``ahrs`` ("auto": "faithful" with a magnetometer,
    "robust" without; "faithful": ``ahrs-ekf``'s filter; "robust": ``ahrs-ekf-robust``'s settings —
    not the thesis's; the choice is named on the ``slam:`` line), ``heading`` ("auto": "gyro" without
    a magnetometer, "faithful" with one; "gyro": the AHRS filter's heading variance grown as its
    gyro's bias uncertainty integrates, so t2t / t2t-exact / convex take the heading from the SLAM —
    not the thesis's; named on the ``slam:`` line), ``rho_mode`` (``fuse-t2t``: "matrix" by default,
    ``ρ P1^½ P2^½``, which is 4.10 for the diagonal covariances the thesis had and keeps the joint
    covariance valid; "elementwise" is 4.10 as printed). ``cache``: the caller's
    :class:`~fgfusion.fingerprints.ContentCache` for the SLAM preparation (steps 1-2), shared by
    the ``slam`` and ``fuse-*`` calls given the same one (the bench passes its run's).
"""


def _fusion_method(model: str, name: str, default_noise: str, doc: str, takes_rho: bool = False):
    """The bench method of one fusion model: :func:`_fuse` with its model, name and default SLAM
    noise; its signature is :func:`_fuse`'s keywords (``rho`` and ``rho_mode``: ``fuse-t2t``'s
    only), so the registry checks and documents the options as for a function written out."""
    hidden = {"model", "default_noise", "name"} | (set() if takes_rho else {"rho", "rho_mode"})
    sig = inspect.signature(_fuse)
    signature = sig.replace(parameters=[p for p in sig.parameters.values() if p.name not in hidden])

    def run(sequence, **options):
        signature.bind(sequence, **options)  # an option this model does not take: TypeError
        return _fuse(model, sequence, default_noise=default_noise, name=name, **options)

    run.__signature__ = signature
    run.__name__ = run.__qualname__ = "run_" + name.replace("-", "_")
    run.__doc__ = doc + _DOC_PARAMS
    return run


run_fuse_augmented = _fusion_method("augmented", "fuse-augmented", "rest", """Augmented observation vector
    (4.3–4.4); SLAM noise from its rest statistics.""")
run_fuse_mmse = _fusion_method("mmse", "fuse-mmse", "rest", """MMSE measurement fusion (4.5–4.6); SLAM
    noise from its rest statistics.""")
run_fuse_t2t = _fusion_method("t2t", "fuse-t2t", "reported", """Track-to-track fusion with
    P12 = ρ√(P1∘P2) (4.7–4.8, 4.10; ``rho``: the thesis's 0.4 with a magnetometer, matched on the
    tracks without one); the SLAM's reported covariance. ``rho_mode``: "elementwise"
    (4.10 as printed, on every element of the error-state covariances) or "diagonal" (its
    diagonal only).""", takes_rho=True)
run_fuse_t2t_exact = _fusion_method("t2t-exact", "fuse-t2t-exact", "reported", """Track-to-track fusion
    with the recursive cross-covariance (4.7–4.9).""")
run_fuse_convex = _fusion_method("convex", "fuse-convex", "reported", """Basic convex combination,
    P12 = 0 (4.11–4.12).""")
run_fuse_mtf = _fusion_method("mtf", "fuse-mtf", "rest", """Modified track-to-track fusion (4.1.2.2):
    common prediction from the fused estimate, two measurement corrections with R^m — the SLAM's
    from its rest statistics, as the measurement-fusion models (its R^m is a measurement noise, and
    the thesis's MTF figure, 1.27e-5 ≈ the augmented model's 1.31e-5, is only reachable with it);
    ``slam_noise="reported"`` for the other reading.""")


def run_slam(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
             sync: str = "hold", slam=None, camera_to_imu: str = "auto",
             lost_after_s: float = 0.5, acc_offset: str = "auto", time_offset="auto",
             gravity: str = "auto", failures: bool = True, cache: ContentCache | None = None) -> OrientationTrack:
    """The SLAM stream alone, aligned to the navigation frame. ``sync="hold"``: on the IMU time
    line by the zero-order hold (what the fusion models see; a held sample lags the motion by up
    to one SLAM interval); ``valid`` is False before the first sample and while tracking is lost
    (the last pose is held there, as a display would). ``sync="own-time"``: the aligned samples at
    their own time stamps (the scorer interpolates between them). ``cov`` is the reported
    covariance in the body frame (without one, the SLAM's jitter statistics)."""
    from kalman_baseline import fusion as kf
    if sync not in ("hold", "own-time"):
        raise ValueError(f"sync must be 'hold' or 'own-time', got {sync!r}")
    inp = prepare(sequence, align_world=align, align_window_s=align_window_s, camera_to_imu=camera_to_imu,
                  sync="hold", lost_after_s=lost_after_s, slam=slam, acc_offset=acc_offset,
                  time_offset=time_offset, gravity=gravity, failures=failures, cache=cache)
    nav = inp.slam_nav
    if sync == "own-time":
        t = nav.t
        j = np.arange(len(nav))
        valid = nav.valid.copy()
    else:
        t = sequence.imu.t
        j = np.clip(np.searchsorted(nav.t, t, side="right") - 1, 0, len(nav) - 1)
        valid = inp.schedule.index >= 0
    q = rot.frame_from_ned(nav.quat_wxyz[j], sequence.nav_frame)
    if nav.cov is not None:
        cov = nav.cov[j]
    else:
        cov = None
    extras = {}
    if cov is None:
        # no reported covariance: the rest statistics' Euler covariance mapped back to rotation
        cov = np.empty((len(t), 3, 3))
        # the rest statistics are of the NED Euler angles of the (levelled) filter body
        q_ned = level(nav, inp.ahrs_inputs.get("q_level_body")).quat_wxyz[j]
        q_lb = inp.ahrs_inputs.get("q_level_body")
        R_bl = np.eye(3) if q_lb is None else rot.to_matrix(rot.conj(q_lb))
        for k in range(len(t)):
            e = rot.euler_zyx(q_ned[k])
            Jinv = np.linalg.inv(kf.euler_rate_jacobian(e[0], e[1]))
            cov[k] = R_bl @ Jinv @ inp.R_rest @ Jinv.T @ R_bl.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    extras["slam_used"] = valid
    extras["heading_free"] = np.full(len(t), sequence.imu.mag is None)
    tr = OrientationTrack(t, rot.normalize(q), cov, sequence.nav_frame, valid, extras, "slam",
                          backend="numpy")  # the aligned SLAM stream itself: no filter runs
    tr.alignment = _alignment_in(inp.alignment, sequence.nav_frame)
    tr.alignment.info["sync"] = f"{sync} (given)"  # the stream's own schedule, not prepare's hold
    return tr
