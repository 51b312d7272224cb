"""The alignment of a SLAM stream, step by step: camera mount (hand-eye), clock offset, failures,
world fit; each step's result is immutable, :func:`align` gathers them into an
:class:`~fgfusion.alignment.result.Alignment` and :func:`fit_world` returns a new one with the
world rotations.

The fits use an initial window of the sequence (the AHRS estimate there is the reference, so the
alignment inherits the AHRS's absolute error, averaged over the window). The window's data is
used non-causally (the thesis ran everything offline too).
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from .. import rotations as rot
from ..rest import TIME_TOL_S, count_upto, leading_mask, upto_mask
from ..types import OrientationTrack
from .association import TrackInterpolator, as_interpolator
from .clock import estimate_time_offset
from .failures import detect_slam_failures
from .result import WARN_RESIDUAL_DEG, Alignment
from .rotation_fit import (
    PrefixConditioning,
    auto_window,
    estimate_world_to_nav,
    growing_window,
    robust_hand_eye,
    undetermined_axis,
    warn_world_residual,
)

log = logging.getLogger(__name__)

__all__ = ["align", "fit_world"]

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _fallback(fallback) -> tuple[np.ndarray, str] | None:
    """``(q, label)`` of a fallback given as such (:func:`.sources.resolve_camera_to_imu`) or as a
    bare rotation (labelled by what it is: identity or a calibration)."""
    if fallback is None:
        return None
    if isinstance(fallback, tuple):
        q, label = fallback
        return rot.normalize(np.asarray(q, float)), label
    q = rot.normalize(np.asarray(fallback, float))
    return q, ("fallback-identity" if rot.angle_between(q, IDENTITY) < 1e-12 else "fallback-known")


def align(ref: OrientationTrack, slam: OrientationTrack, *, window_s: float | None = None,
          t_start: float | None = None, q_imu_cam_wxyz: np.ndarray | None = None,
          camera_to_imu: str | None = None, relative_ref: OrientationTrack | None = None,
          lag_s: float = 0.5, min_angle_rad: float = np.radians(2.0), gravity: str = "auto",
          heading_window_s: float | None = None, time_offset="none", failures: bool = True,
          fallback_q_imu_cam_wxyz=None, warn_residual_deg: float = WARN_RESIDUAL_DEG,
          world: bool = True) -> Alignment:
    """Estimate the alignment of a SLAM stream to the navigation frame.

    ``ref``: a body→nav orientation estimate (e.g. the AHRS EKF's); ``slam``: camera (or body)
    →SLAM-world orientations. ``window_s`` (from ``t_start``, default the SLAM's first sample;
    ``None`` = :func:`auto_window`) is where the hand-eye rotation is fitted.
    ``q_imu_cam_wxyz`` known → not fitted (``camera_to_imu`` names where it came from: "known" or
    "identity"); otherwise hand-eye, and when the motion leaves it undetermined (rotation about one
    axis only) ``fallback_q_imu_cam_wxyz`` (a rotation, or ``(q, label)`` from
    :func:`~fgfusion.alignment.sources.resolve_camera_to_imu`) is used with a warning naming the
    axis and what the fallback is — without a fallback that is an error, never a silent drop.
    ``relative_ref``: a body orientation track for the relative rotations (hand-eye, time offset,
    failure checks; e.g. :func:`gyro_track`), default ``ref``.

    ``time_offset``: "none" (0), "auto" (:func:`estimate_time_offset`) or seconds. ``failures``:
    detect re-initialisations (each segment gets its own world rotation) and bad poses
    (:func:`detect_slam_failures`). ``gravity``: the world fit's mode
    (:func:`estimate_world_to_nav`; "auto" here, with no word about the source, is "free": a
    sequence's is resolved by :func:`~fgfusion.alignment.sources.resolve_gravity`). ``heading_window_s``: fit each segment's heading only on its
    first seconds (for a reference without a magnetometer, whose heading drifts); None = all.
    A world residual above ``warn_residual_deg`` is warned about, naming what to check.
    ``world=False``: stop before the world fit (:func:`fit_world` does it later, e.g. against a
    smoother's initial estimate)."""
    rel = ref if relative_ref is None else relative_ref
    t0 = float(slam.t[0] if t_start is None else t_start)
    inside = slam.valid & (slam.t >= ref.t[0]) & (slam.t <= ref.t[-1])
    if inside.sum() < 3:
        raise ValueError(f"SLAM stream {slam.t[0]:.3f}–{slam.t[-1]:.3f} s and the IMU "
                         f"{ref.t[0]:.3f}–{ref.t[-1]:.3f} s overlap in {int(inside.sum())} valid SLAM samples; "
                         "at least 3 are needed (is the SLAM on the IMU's clock, in seconds?)")
    if window_s is None:
        window_s = auto_window(ref, slam, lag_s=lag_s, min_angle_rad=min_angle_rad)
    t1 = t0 + float(window_s)
    m = inside & (slam.t >= t0) & upto_mask(slam.t, t1)  # (its end up to TIME_TOL_S: whatever the clock's start)
    if m.sum() < 3:
        raise ValueError(f"alignment window [{t0:.3f}, {t1:.3f}] s holds {int(m.sum())} valid SLAM "
                         "samples inside the reference's span; at least 3 are needed")
    info: dict = {"window_samples": int(m.sum())}
    # one interpolator of the relative reference for the hand-eye, the offset search and the
    # failure check (each evaluates it many times; the caller's when it passes one)
    rel_at = as_interpolator(rel)

    def hand_eye(offset):
        ts = slam.t[m]
        q_rel = rel_at(ts + offset)
        return robust_hand_eye(q_rel, slam.quat_wxyz[m], ts, lag_s, min_angle_rad)

    def he_info(he):
        return {f"hand_eye_{k}": he[k] for k in he.keys() if k != "q_imu_cam_wxyz"
                and not (k == "dropped_pairs" and he[k] == 0)}

    offset = 0.0 if time_offset in ("none", None) else (None if time_offset == "auto" else float(time_offset))
    how = camera_to_imu or ("known" if q_imu_cam_wxyz is not None else "estimated")
    if q_imu_cam_wxyz is not None:
        q_ic = rot.normalize(np.asarray(q_imu_cam_wxyz, dtype=float))
    else:
        try:
            he = hand_eye(offset or 0.0)
        except ValueError as exc:
            axis = undetermined_axis(slam.quat_wxyz[m], slam.t[m], lag_s, min_angle_rad)
            msg = (f"camera-to-IMU rotation undetermined: the camera turned about one axis only "
                   f"(camera axis {np.round(axis, 2).tolist()}), so the mount's rotation about it is not "
                   "observable")
            fb = _fallback(fallback_q_imu_cam_wxyz)
            if fb is None:
                raise ValueError(f"{msg}; pass camera_to_imu='known' (a calibration) or 'identity' "
                                 f"(poses of the IMU body) — {exc}") from None
            q_ic, how = fb
            log.warning("%s; using the fallback: %s", msg,
                        "the calibration's rotation" if how == "fallback-known"
                        else "identity (no calibration: are the poses of the IMU body?)")
            info["hand_eye_undetermined_axis_cam"] = axis
        else:
            q_ic = he.q_imu_cam_wxyz
            info.update(he_info(he))
    if offset is None:
        to = estimate_time_offset(rel_at, slam.subset(inside) if not inside.all() else slam, q_ic)
        offset = to.offset_s
        info.update(time_offset_sigma_s=to.sigma_s, time_offset_pairs=to.pairs,
                    time_offset_residual_rad=to.residual_rad)
        if how == "estimated" and offset != 0.0:
            he = hand_eye(offset)  # the hand-eye again on the corrected stamps
            q_ic = he.q_imu_cam_wxyz
            info.update(he_info(he))
    if how == "estimated":
        info["hand_eye_from_identity_deg"] = float(np.degrees(rot.angle_between(q_ic, np.array([1.0, 0.0, 0.0, 0.0]))))

    n = len(slam)
    if failures:
        fd = detect_slam_failures(rel_at, slam, q_ic, offset_s=offset)
        segment, outlier, breaks, n_out = fd.segment, fd.outlier, fd.breaks, fd.outliers
        n_valid = int(inside.sum())
        if len(breaks) + n_out > max(3, 0.2 * n_valid):
            # not a SLAM that failed now and then: the stream disagrees with the gyro everywhere
            log.warning("SLAM: %d of %d poses disagree with the gyro's rotation between them; this is not "
                        "tracking failure but a convention: check the quaternion order (wxyz vs xyzw), "
                        "whether the poses are of the camera or the IMU body, the time unit; the stream "
                        "is used as one segment", len(breaks) + n_out, n_valid)
            segment, outlier = np.where(inside, 0, -1), np.zeros(n, bool)
            breaks, n_out = [], 0
            info["disagrees_with_gyro"] = True
        info.update(gaps=fd.gaps, breaks=breaks)
        for tb in breaks:
            log.warning("SLAM re-initialised (its world jumped) at t = %.3f s: a new segment, aligned on its own", tb)
        if n_out:
            log.warning("SLAM: %d single poses disagree with the gyro (flipped or wild) and are left out: "
                        "indices %s", n_out, np.flatnonzero(outlier)[:20].tolist())
    else:
        segment = np.where(inside, 0, -1)
        outlier = np.zeros(n, bool)
    al = Alignment(IDENTITY.copy(), q_ic, (t0, t1), how, "not fitted", info,
                   time_offset_s=float(offset), segment=segment, outlier=outlier)
    if world:
        al = fit_world(ref, slam, al, gravity=gravity, heading_window_s=heading_window_s,
                       warn_residual_deg=warn_residual_deg, relative_ref=None if relative_ref is None else rel_at)
    log.info("SLAM alignment over [%.1f, %.1f] s: %s", t0, t1, al.summary())
    return al


def fit_world(ref: OrientationTrack, slam: OrientationTrack, al: Alignment, *, gravity: str = "auto",
              heading_window_s: float | None = None, warn_residual_deg: float = WARN_RESIDUAL_DEG,
              relative_ref: OrientationTrack | TrackInterpolator | None = None) -> Alignment:
    """Each segment's ``q_nav_slam`` (:func:`estimate_world_to_nav`) against ``ref``, with the
    alignment's camera-to-IMU rotation, time offset and segments: a new :class:`Alignment`.
    A residual above ``warn_residual_deg`` is warned about; with ``relative_ref`` (the gyro's
    rotations, :func:`align`'s) the warning says whether ``ref`` or the SLAM stream is the suspect
    (:func:`~fgfusion.alignment.rotation_fit.warn_world_residual`)."""
    q_ic, offset, segment, outlier = al.q_imu_cam_wxyz, al.time_offset_s, al.segment, al.outlier
    inside = slam.valid & ~outlier & (slam.t + offset >= ref.t[0]) & (slam.t + offset <= ref.t[-1])
    info = dict(al.info)
    q_nb_all = TrackInterpolator(ref)(slam.t + offset)
    seg_q, rms_all, gused = [], [], "free"
    first = None  # the first fitted segment's samples (the residual warned about is that segment's)
    mode = "free" if gravity == "auto" else gravity
    for sid in range(int(segment.max()) + 1 if (segment >= 0).any() else 0):
        sm = (segment == sid) & inside
        if sm.sum() == 0:
            seg_q.append(IDENTITY.copy())
            continue
        hm = None
        if heading_window_s is not None:
            ts = slam.t[sm]
            hm = leading_mask(ts, heading_window_s)  # (its end up to TIME_TOL_S)
        wn = estimate_world_to_nav(q_nb_all[sm], slam.quat_wxyz[sm], q_ic, gravity=mode, heading_mask=hm)
        seg_q.append(wn.q_nav_slam_wxyz)
        rms_all.append(wn.rms_rad)
        if first is None:
            first = (sm, hm)
        if sid == 0:
            gused = wn.gravity
            info.update(world_tilt_deg=float(np.degrees(wn.tilt_rad)))
    world_rms = float(rms_all[0]) if rms_all else float("nan")
    info.update(world_rms_rad=world_rms, world_gravity=gused, segments=len(seg_q),
                outliers=int(outlier.sum()))
    if first is not None:
        sm, hm = first

        def on_the_gyro():
            """The gyro's rotations (``relative_ref``) at the first segment's samples, carried from
            ``ref``'s orientation at its first sample."""
            q_g = as_interpolator(relative_ref)(slam.t[sm] + offset)
            return rot.mul(rot.mul(q_nb_all[sm][0], rot.conj(q_g[0])), q_g)
        warn_world_residual(world_rms, ref.name, None if relative_ref is None else on_the_gyro,
                            slam.quat_wxyz[sm], q_ic, gravity=mode, heading_mask=hm, warn_deg=warn_residual_deg)
    return replace(al, q_nav_slam_wxyz=seg_q[0] if seg_q else IDENTITY.copy(),
                   segment_q_nav_slam_wxyz=np.array(seg_q), world_to_nav="estimated", info=info)


def preparation_time(rel: OrientationTrack, slam: OrientationTrack, *, offset: bool, hand_eye: bool,
                     min_s: float = 10.0, step_s: float = 2.0, min_intervals: int = 20,
                     max_offset_s: float = 0.25, min_rate_rad_s: float = np.radians(2.0),
                     lag_s: float = 0.5, min_angle_rad: float = np.radians(2.0),
                     conditioning: float = 0.2) -> float:
    """The IMU time from which an online consumer can prepare the SLAM stream from what has
    arrived: the end of the shortest initial window (≥ ``min_s`` from the SLAM's first sample, in
    ``step_s`` steps) holding ``min_intervals`` SLAM intervals turning faster than
    ``min_rate_rad_s`` (when the clock ``offset`` is to be estimated) and rotation about two axes
    (when the ``hand_eye`` is). Each window looks only at the samples inside it (causal); none
    suffices → the end of the data (the SLAM then joins nothing)."""
    t0 = max(float(rel.t[0]), float(slam.t[0]))
    t_end = min(float(rel.t[-1]), float(slam.t[-1]) + max_offset_s)
    if not (offset or hand_eye):
        return t0
    # each window's samples are a prefix of the valid ones from t0: what each asks of them (the
    # turning intervals so far, the hand-eye conditioning) computed once for the whole stream
    sel = slam.valid & (slam.t >= t0)
    ts, q = slam.t[sel], slam.quat_wxyz[sel]
    fast = np.cumsum(rot.angle_between(q[:-1], q[1:]) / np.maximum(np.diff(ts), 1e-9) >= min_rate_rad_s)
    cond = PrefixConditioning(q, ts, lag_s, min_angle_rad) if hand_eye else None

    def accept(w):
        n = count_upto(ts, t0 + w - max_offset_s)
        ok = n > 2
        if ok and offset:
            ok = int(fast[n - 2]) >= min_intervals  # (the n − 1 intervals of the first n samples)
        if ok and hand_eye:
            ok = cond(n) >= conditioning
        return ok
    w = growing_window(t0, t_end, accept, min_s=min_s, step_s=step_s)
    return float(rel.t[-1]) if w is None else float(t0 + w)


def _causal_override(fd, inside: np.ndarray, min_valid: int = 20):
    """The "disagrees with the gyro everywhere" test of :func:`align` as known at each sample: from
    the first sample where the flags so far exceed max(3, 20 %) of the valid samples so far (after
    ``min_valid`` of them), the stream is one segment on (the earlier verdicts stand: they were
    used). Returns ``(segment, outlier, at)`` with ``at`` the index (None: never)."""
    flag = fd.outlier.copy()
    seg = fd.segment.copy()
    starts = np.zeros(len(seg), bool)
    # a segment start: a sample whose segment number is above the previous valid one's
    valid_seg = np.flatnonzero(seg >= 0)
    if len(valid_seg) > 1:
        inc = np.flatnonzero(np.diff(seg[valid_seg]) > 0) + 1
        starts[valid_seg[inc]] = True
    n_flag = np.cumsum(flag | starts)
    n_valid = np.cumsum(inside)
    over = (n_valid >= min_valid) & (n_flag > np.maximum(3, 0.2 * n_valid))
    if not over.any():
        return seg, flag, None
    at = int(np.argmax(over))
    last = int(seg[:at + 1][seg[:at + 1] >= 0][-1]) if (seg[:at + 1] >= 0).any() else 0
    seg[at + 1:] = np.where(inside[at + 1:], last, -1)
    flag[at + 1:] = False
    return seg, flag, at


def _judged_at_the_hand_eye(fd, fd_he, known, t_he: float):
    """The failure verdicts at an unchecked provisional mount (``fd``) that were known before the
    hand-eye (``known`` < ``t_he``: they may have been used) stand; from the first sample whose
    verdict was not known by then on, the verdicts at the hand-eye's mount (``fd_he``), known from
    ``t_he`` on, their segments numbered on from the provisional's last (a break the hand-eye's check
    finds right there kept). Returns the spliced failures and, per sample, the time its verdict's
    mount is known (-inf / ``t_he``)."""
    late = ~(known < t_he)  # (an undecided verdict, NaN: late)
    k = int(np.argmax(late)) if late.any() else len(late)
    seg_p, seg_h = fd.segment, fd_he.segment
    before_p, before_h, after_h = seg_p[:k][seg_p[:k] >= 0], seg_h[:k][seg_h[:k] >= 0], seg_h[k:][seg_h[k:] >= 0]
    base = int(before_p[-1]) if len(before_p) else 0
    ref = int(before_h[-1]) if len(before_h) else (int(after_h[0]) if len(after_h) else 0)
    segment = seg_p.copy()
    segment[k:] = np.where(seg_h[k:] >= 0, seg_h[k:] - ref + base, -1)
    outlier = np.concatenate([fd.outlier[:k], fd_he.outlier[k:]])
    decided = np.concatenate([fd.decided_t[:k], fd_he.decided_t[k:]])
    t_check = np.where(np.arange(len(segment)) >= k, t_he, -np.inf)
    return replace(fd, segment=segment, outlier=outlier, decided_t=decided), t_check


def turning_intervals(t: np.ndarray, q: np.ndarray, valid: np.ndarray, min_angle_rad: float, max_span_s: float,
                      max_gap_s: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i0, i1)`` of valid samples between which the stream turns by ≥
    ``min_angle_rad``, end to end in time order: each interval starts at the last one's end and
    closes at the first sample that has turned that far from its start, its start moved on while
    it spans more than ``max_span_s`` (a single step may span more: consecutive samples up to
    ``max_gap_s`` apart, which also breaks the chain). At a camera's rate no step turns 3°
    (EuRoC V1_01: median 0.6° in 50 ms) but a few steps do; each pair depends only on the samples
    up to its end (a prefix of the stream gives a prefix of the pairs)."""
    v = np.flatnonzero(valid)
    tv, qv = t[v].tolist(), rot.normalize(np.asarray(q, float)[v]).tolist()
    cos_half = float(np.cos(min_angle_rad / 2.0))
    i0, i1 = [], []
    a = 0
    for b in range(1, len(v)):
        # (spans up to the bound's TIME_TOL_S: two 20 Hz steps span max_span_s 0.1 s whatever the clock's start)
        if tv[b] - tv[b - 1] > max_gap_s + TIME_TOL_S:
            a = b
            continue
        while a < b - 1 and tv[b] - tv[a] > max_span_s + TIME_TOL_S:
            a += 1
        qa, qb = qv[a], qv[b]
        if abs(qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]) <= cos_half:  # (q and −q alike)
            i0.append(v[a])
            i1.append(v[b])
            a = b
    return np.array(i0, int), np.array(i1, int)


def _choose_mount(rel_at: TrackInterpolator, slam: OrientationTrack, candidates: list, max_offset_s: float,
                  min_pairs: int = 5, min_angle_rad: float = np.radians(3.0), ratio: float = 0.5,
                  max_span_s: float = 0.1):
    """The first IMU time T (in 1 s steps from the SLAM's first stamp) at which, on the SLAM
    intervals stamped up to T − ``max_offset_s`` turning by ≥ ``min_angle_rad`` (at least
    ``min_pairs``; :func:`turning_intervals`: a step, or a few consecutive ones within
    ``max_span_s``), one candidate mount's median disagreement with the gyro is below ``ratio`` ×
    every other's; ``(T, that mount, True)``. None decides: ``(end of the data, the first candidate,
    False)``; a single distinct candidate: ``(the first stamp, it, False)`` (nothing to choose).

    ``max_span_s`` 0.1 s (two steps at 20 Hz): single steps never turn 3° at EuRoC V1_01's camera
    rate (the choice never came; camera runs 1 / 2 / 4 choose identity, checked, at 5.25 / 6.25 /
    6.25 s of SLAM); longer spans choose earlier on sim:thesis too (15 Hz, its choice at 53–61 s: 0.1 s
    53–54 s, 0.15 s 49–53 s, 1 s 23–24 s, which cost its online modes 0.2406 → 0.2524° / 0.2005 →
    0.2210°: joining its SLAM before its hand-eye; docs/smoother.md)."""
    from .association import pair_residuals
    uniq = [candidates[0]] + [q for q in candidates[1:] if rot.angle_between(q, candidates[0]) > np.radians(5.0)]
    if len(uniq) == 1:
        return float(slam.t[0]), uniq[0], False
    v = slam.valid & (slam.t >= rel_at.t0 + max_offset_s)
    i0, i1 = turning_intervals(slam.t, slam.quat_wxyz, v, min_angle_rad, max_span_s)
    if not len(i0):
        return float(rel_at.t1), uniq[0], False
    # each T's intervals are a prefix of these (in time order): their residuals once per candidate
    res = [pair_residuals(rel_at, slam.t, slam.quat_wxyz, q, 0.0, i0, i1) for q in uniq]
    T = float(slam.t[0]) + max_offset_s + 1.0
    while T <= rel_at.t1:
        n = count_upto(slam.t[i1], T - max_offset_s)
        if n >= min_pairs:
            r = np.array([np.median(rq[:n]) for rq in res])
            b = int(np.argmin(r))
            if np.all(r[b] < ratio * np.delete(r, b)):
                return T, uniq[b], True
        T += 1.0
    return float(rel_at.t1), uniq[0], False


def align_causal(rel: OrientationTrack, slam: OrientationTrack, *, q_imu_cam_wxyz=None,
                 camera_to_imu: str | None = None, time_offset="none", failures: bool = True,
                 fallback_q_imu_cam_wxyz=None, max_offset_s: float = 0.25,
                 offset_prior_sigma_s: float = 0.05, offset_wait_s: float = 0.0) -> Alignment:
    """:func:`align` (without the world fit) for an online consumer: every verdict from the data
    that has arrived when it is used, and the stream usable from its first pose on.
    ``rel``: the gyro's dead reckoning (:func:`gyro_track`).

    * The clock offset ("auto"): :func:`running_time_offset`, re-run as poses arrive; each sample
      takes the latest estimate known at its stamp (before the first: 0 ± ``offset_prior_sigma_s``),
      ``time_offset_track`` / ``time_offset_sigma_track`` per sample, the estimates over time in
      ``info["time_offset_history"]`` (known at, offset, σ, pairs).
    * The camera mount, when estimated: a provisional one (the fallback: the calibration or
      identity) from the first pose, the consumer refining it (the graph's variable C); the
      hand-eye once the motion determines it (:func:`preparation_time`: rotation about two axes,
      fitted on the data up to then) is in ``info`` and serves the offset search from then on
      (the failure check keeps the provisional mount when the gyro chose it: its verdicts must not
      change meaning midway; an unchecked one is no mount to judge at: the verdicts known before
      the hand-eye stand, the later ones are the check's at the hand-eye's mount, known from its
      time on).
    * The failure check (:func:`detect_slam_failures`) is causal by construction: each sample's
      verdict looks at a bounded number of later samples, and ``decided_t`` says when it is known;
      the "disagrees everywhere" fallback is applied from the time it is known on.

    The result's ``known_t`` is, per SLAM sample, the IMU time from which it may be used: its own
    arrival (stamp + offset), its offset's estimate, its failure verdict and (an estimated mount)
    its mount's determination: the gyro's choice of the provisional one, else the hand-eye (a
    single candidate, unchecked: from the first pose)."""
    from .clock import running_time_offset
    estimate_offset = time_offset == "auto"
    n = len(slam)
    info: dict = {}
    t_first = float(slam.t[slam.valid][0]) if slam.valid.any() else float(rel.t[-1])
    rel_at = TrackInterpolator(rel)  # one for every step below (a view ``upto`` a time where one needs the past)
    if q_imu_cam_wxyz is None:  # estimated: provisional until the hand-eye is determined
        q_prov, how = _fallback(fallback_q_imu_cam_wxyz) or (IDENTITY.copy(), "fallback-identity")
        how = "estimated"
        t_he = preparation_time(rel, slam, offset=False, hand_eye=True, max_offset_s=max_offset_s)
        q_he = None
        if t_he < rel.t[-1]:
            # what has arrived by t_he, the samples on its bounds included (whatever the clock's start)
            rel_past = rel.subset(upto_mask(rel.t, t_he))
            past = slam.valid & upto_mask(slam.t, t_he - max_offset_s)
            try:
                head = align(rel_past, slam.subset(past), camera_to_imu=camera_to_imu, relative_ref=rel_at.upto(t_he),
                             time_offset=time_offset, failures=False, fallback_q_imu_cam_wxyz=fallback_q_imu_cam_wxyz,
                             world=False)
            except ValueError as exc:
                log.warning("SLAM (online): no hand-eye from the data up to t = %.1f s (%s); the provisional "
                            "mount stays (the graph refines it)", t_he, exc)
            else:
                if head.camera_to_imu == "estimated":
                    q_he = head.q_imu_cam_wxyz
                    info.update({k: v for k, v in head.info.items() if k.startswith("hand_eye")})
                    info["hand_eye_at_s"] = t_he
                    info["q_imu_cam_hand_eye_wxyz"] = q_he
        # the provisional mount: the fallback or identity (a calibration given for body poses, or
        # none for camera poses, is 90° off), whichever the gyro agrees with first
        t_choice, q_prov, checked = _choose_mount(rel_at, slam, [q_prov, IDENTITY.copy()], max_offset_s)
        info["provisional_mount_at_s"] = t_choice
        # whether the gyro chose it (from provisional_mount_at_s on): with no calibration there is
        # no other candidate and identity is taken unchecked (the windowed solvers wait for the hand-eye)
        info["provisional_mount_checked"] = checked
        q_ic = q_prov
        switch = t_he if q_he is not None else np.inf
        # when a sample's mount is determined: the gyro's choice of the provisional one, else (none
        # decided: t_choice is the end of the data) the hand-eye's time; a single candidate is taken
        # from the first pose (nothing to choose; the online modes wait for the graph's hand-eye)
        t_mount = t_choice if checked else min(t_choice, switch)
        # an unchecked provisional mount (120° off on sim:thesis read as a recording: false
        # re-initialisations) is no mount to judge failures at once the hand-eye is known
        q_check = None if checked or q_he is None else q_he

        def mount_at(T):  # (None: no mount to estimate the offset with yet)
            return q_he if T >= switch else (q_prov if checked else None)
    else:
        q_ic = rot.normalize(np.asarray(q_imu_cam_wxyz, float))
        q_check = None
        how = camera_to_imu or "known"
        switch = np.inf

        def mount_at(T):
            return q_ic
    inside = slam.valid & (slam.t >= rel.t[0]) & (slam.t <= rel.t[-1])
    track = sigma_track = None
    if estimate_offset:
        ro = running_time_offset(rel_at, slam, mount_at, max_offset_s=max_offset_s, prior_sigma_s=offset_prior_sigma_s)
        track, sigma_track, t_est = ro.at(slam.t, offset_wait_s)
        offset = float(ro.offset_s[-1]) if len(ro.offset_s) else 0.0
        info["time_offset_history"] = ro.table()
        info["time_offset_sigma_s"] = float(ro.sigma_s[-1]) if len(ro.sigma_s) else offset_prior_sigma_s
        if len(ro.pairs):
            info["time_offset_pairs"] = int(ro.pairs[-1])
        t_ready = float(ro.t_known[0]) if len(ro.t_known) else float(rel.t[-1])
        off_used = track
    else:
        offset = 0.0 if time_offset in ("none", None) else float(time_offset)
        t_est = np.full(n, -np.inf)
        t_ready = t_first
        off_used = offset
    info["prepared_at_s"] = t_ready
    if failures:
        fd = detect_slam_failures(rel_at, slam, q_ic, offset_s=off_used)
        t_check = -np.inf
        if q_check is not None:
            fd, t_check = _judged_at_the_hand_eye(fd, detect_slam_failures(rel_at, slam, q_check, offset_s=off_used),
                                                  np.fmax(fd.decided_t, slam.t) + off_used, t_he)
        segment, outlier, decided = fd.segment, fd.outlier, fd.decided_t
        gaps = fd.gaps
        segment, outlier, at = _causal_override(fd, inside)
        if at is not None:
            log.warning("SLAM (online): from t = %.3f s on, the poses disagree with the gyro's rotation too "
                        "often for tracking failure (check the quaternion order, body vs camera poses, the "
                        "time unit): the failure check is off from there", slam.t[at])
            info["disagrees_with_gyro_from_s"] = float(slam.t[at])
            decided = decided.copy()
            decided[at + 1:] = np.where(np.isnan(decided[at + 1:]), slam.t[at + 1:], decided[at + 1:])
        breaks = [float(slam.t[i]) for i in np.flatnonzero(np.diff(np.maximum.accumulate(
            np.where(segment >= 0, segment, 0))) > 0) + 1]
        info.update(gaps=gaps, breaks=breaks)
        known = np.maximum(np.fmax(decided, slam.t) + off_used, t_check)
        known[np.isnan(decided)] = np.inf
    else:
        segment = np.where(inside, 0, -1)
        outlier = np.zeros(n, bool)
        known = slam.t + off_used
    known = np.maximum(known, t_est)  # the offset a sample uses was estimated by then
    if q_imu_cam_wxyz is None:
        known = np.maximum(known, t_mount)  # and its mount determined
    al = Alignment(IDENTITY.copy(), q_ic, (float(slam.t[0]), t_ready), how, "not fitted", info,
                   time_offset_s=float(offset), segment=segment, outlier=outlier, known_t=known,
                   time_offset_track=None if track is None else np.asarray(track, float),
                   time_offset_sigma_track=None if sigma_track is None else np.asarray(sigma_track, float))
    log.info("SLAM alignment (online, from the first pose; offset first known at %.1f s): %s", t_ready, al.summary())
    return al
