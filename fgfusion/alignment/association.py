"""Association of a SLAM stream with the gyro: which samples pair up and what the gyro says about
the rotation between them (evo keeps this ``sync`` step apart from ``align``; so do we).

Nothing here fits a rotation: the relative-rotation pairs, the slerp of a track at arbitrary
times, the gyro's dead reckoning and the residual of a SLAM interval against the gyro's are the
common inputs of the clock-offset search (:mod:`.clock`), the failure check (:mod:`.failures`)
and the hand-eye fit (:mod:`.rotation_fit`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .. import rotations as rot
from ..rest import count_before, count_upto
from ..types import OrientationTrack

__all__ = ["gyro_track", "lag_pairs", "relative_rotation_pairs", "consecutive_pairs", "pair_residuals",
           "pair_residuals_at_offsets", "TrackInterpolator", "as_interpolator"]

GYRO_INTERVALS = ("forward", "backward")


def gyro_track(t: np.ndarray, gyr_rad_s: np.ndarray, bias_rad_s=None, frame: str = "gyro",
               interval: str = "forward") -> OrientationTrack:
    """Dead reckoning from identity, with the same gyro interval convention as the graph's
    profiles (:attr:`fgfusion.graph.params.SmootherParams.gyro_interval`):

    * ``"backward"`` (the real profile's, VQF's and BROAD's): sample k is the mean rate over
      (t_{k−1}, t_k], so ``q_k = q_{k−1} ⊗ Exp((ω_k − b) Δt_k)``;
    * ``"forward"`` (the simulator's): sample k covers [t_k, t_{k+1}),
      ``q_{k+1} = q_k ⊗ Exp((ω_k − b) Δt_k)``.

    Integrating a backward-stamped gyro forward shifts the track one IMU period early, and a
    clock-offset search against it absorbs that period. Its absolute orientation is meaningless,
    its relative rotations over a second are accurate to the gyro noise (≈0.06° over 0.5 s at the
    thesis's σ), far better than an AHRS whose estimate follows its noisy inclinometer/compass."""
    if interval not in GYRO_INTERVALS:
        raise ValueError(f"gyro_track interval: expected 'forward' or 'backward', got {interval!r}")
    t = np.asarray(t, dtype=float)
    w = np.asarray(gyr_rad_s, dtype=float) - (0.0 if bias_rad_s is None else np.asarray(bias_rad_s))
    rates = w[:-1] if interval == "forward" else w[1:]
    steps = rot.exp(rates * np.diff(t)[:, None])
    out = np.empty((len(t), 4))
    out[0] = (1.0, 0.0, 0.0, 0.0)
    # a sequential product, written out on Python floats (rot.mul's formula, the same roundings;
    # rot.mul on single rows costs ~30 µs a step, most of the fusion methods' time)
    pw, px, py, pz = 1.0, 0.0, 0.0, 0.0
    for k, (qw, qx, qy, qz) in enumerate(steps.tolist()):
        pw, px, py, pz = (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                          pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)
        out[k + 1] = (pw, px, py, pz)
    return OrientationTrack(t, rot.normalize(out), frame=frame, name="gyro")


def lag_pairs(t: np.ndarray, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i, j)``: ``j`` the first sample at least ``lag_s`` after ``i`` (those with
    one), a sample ``lag_s`` after ``i`` up to :data:`fgfusion.rest.TIME_TOL_S` taken (a stream on a
    grid — EuRoC's 50 ms in ns — has one there, which float round-off put either side by where the
    clock started). A prefix's pairs (the first n samples) are the ones with ``j < n``."""
    t = np.asarray(t, dtype=float)
    j = count_before(t, t + lag_s)
    ok = j < len(t)
    return np.flatnonzero(ok), j[ok]


def relative_rotation_pairs(q_a: np.ndarray, q_b: np.ndarray, t: np.ndarray, lag_s: float,
                            min_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors of the relative rotations ``q(t_i)⁻¹ ⊗ q(t_j)`` of two synchronised
    orientation series, for pairs ``j`` = the first sample at least ``lag_s`` after ``i``; pairs
    whose camera (``q_b``) rotation is below ``min_angle_rad`` are dropped (noise-dominated).
    Returns ``(rotvec_a, rotvec_b)``."""
    i, j = lag_pairs(t, lag_s)
    vb = rot.log(rot.mul(rot.conj(q_b[i]), q_b[j]))
    big = np.linalg.norm(vb, axis=1) >= min_angle_rad
    i, j = i[big], j[big]  # (q_a's only for the pairs kept: row by row the same numbers)
    return rot.log(rot.mul(rot.conj(q_a[i]), q_a[j])), vb[big]


class TrackInterpolator:
    """``t -> q`` of one track by slerp, clamped to its span ``[t0, t1]``. Built once (O(N)) by the
    caller and passed to what evaluates it many times (the offset search, the failure check, the
    hand-eye: hundreds of calls). It keeps its own copy of the track's stamps and rotations: a
    track changed afterwards does not change it, and the track itself carries nothing (it stays
    equal, copyable and picklable whether or not it was interpolated)."""

    __slots__ = ("t0", "t1", "_slerp", "_arrays")

    def __init__(self, track: OrientationTrack):
        t = np.array(track.t, dtype=float)
        self._slerp = Slerp(t, Rotation.from_quat(rot.wxyz_to_xyzw(np.array(track.quat_wxyz, dtype=float))))
        self.t0, self.t1 = float(t[0]), float(t[-1])
        self._arrays = None

    def __call__(self, t) -> np.ndarray:
        return rot.xyzw_to_wxyz(self._slerp(np.clip(t, self.t0, self.t1)).as_quat())

    def upto(self, t_end: float) -> TrackInterpolator:
        """The interpolator of the track's samples up to ``t_end`` (what has arrived by then: the
        same slerp on them, clamped to the last; a sample stamped on ``t_end``, up to
        :data:`fgfusion.rest.TIME_TOL_S` after it, has arrived whatever the clock's start), sharing
        this one's arrays (a running estimate re-run as data arrives builds no new one)."""
        arrays = self._numpy_arrays()
        view = TrackInterpolator.__new__(TrackInterpolator)
        view._slerp, view._arrays, view.t0 = self._slerp, arrays, self.t0
        view.t1 = float(arrays[0][max(count_upto(arrays[0], t_end) - 1, 0)])
        return view

    def _numpy_arrays(self):
        if self._arrays is None:
            s = self._slerp
            self._arrays = (np.asarray(s.times, float), np.asarray(s.timedelta, float),
                            rot.xyzw_to_wxyz(s.rotations.as_quat()), np.asarray(s.rotvecs, float))
        return self._arrays

    def many(self, t) -> np.ndarray:
        """The same slerp at times of any shape (..., ) -> (..., 4), written in numpy (scipy's
        takes 1-D times, at ~0.1 ms a call): the offset search's grid of offsets × pairs in one
        call. scipy's arithmetic (the interval's start times ``Exp(α·log(q_i⁻¹ q_{i+1}))``), equal
        to :meth:`__call__` to round-off (tests/test_alignment.py)."""
        times, dt, q_lo, steps = self._numpy_arrays()
        t = np.clip(np.asarray(t, float), self.t0, self.t1)
        ind = np.maximum(np.searchsorted(times, t) - 1, 0)  # (t = t0: the first interval, as scipy)
        alpha = (t - times[ind]) / dt[ind]
        return rot.mul(q_lo[ind], rot.exp(steps[ind] * alpha[..., None]))


def as_interpolator(ref: OrientationTrack | TrackInterpolator) -> TrackInterpolator:
    """``ref`` itself when it is an interpolator (the caller's, built once), else a new one of the track."""
    return ref if isinstance(ref, TrackInterpolator) else TrackInterpolator(ref)


def pair_residuals(rel_ref: TrackInterpolator | OrientationTrack, t_slam: np.ndarray, q_slam_cam: np.ndarray,
                   q_imu_cam: np.ndarray, offset_s, i0: np.ndarray, i1: np.ndarray) -> np.ndarray:
    """Angles between the reference's relative rotation over ``[t_i0 + δ, t_i1 + δ]`` and the
    SLAM's over ``[t_i0, t_i1]`` mapped into the body (``q_ic B q_ic⁻¹``). ``offset_s``: one δ, or
    one per SLAM sample (a running estimate): a pair then takes its later sample's δ for both ends
    (a change of δ inside a pair is no rotation). ``rel_ref``: the caller's
    :class:`TrackInterpolator` of the reference, built once for its many calls (a track is
    interpolated anew on each call)."""
    rel_ref = as_interpolator(rel_ref)
    i0, i1 = np.asarray(i0, int), np.asarray(i1, int)
    d = offset_s if np.ndim(offset_s) == 0 else np.tile(np.asarray(offset_s, float)[i1], 2)
    qa = rel_ref(np.concatenate([t_slam[i0], t_slam[i1]]) + d)
    a = rot.mul(rot.conj(qa[:len(i0)]), qa[len(i0):])
    b = rot.mul(rot.mul(q_imu_cam, rot.mul(rot.conj(q_slam_cam[i0]), q_slam_cam[i1])), rot.conj(q_imu_cam))
    return rot.angle_between(a, b)


def pair_residuals_at_offsets(rel_ref: TrackInterpolator | OrientationTrack, t_slam: np.ndarray,
                              q_slam_cam: np.ndarray, q_imu_cam: np.ndarray, offsets_s: np.ndarray,
                              i0: np.ndarray, i1: np.ndarray, block: int = 32) -> np.ndarray:
    """:func:`pair_residuals` at each of several offsets (G,): (G, len(i0)), in blocks of
    ``block`` offsets (the offset search's grid in one numpy pass instead of a call per offset;
    equal to it to round-off, tests/test_alignment.py)."""
    rel_ref = as_interpolator(rel_ref)
    i0, i1 = np.asarray(i0, int), np.asarray(i1, int)
    offsets_s = np.atleast_1d(np.asarray(offsets_s, float))
    n = len(i0)
    b = rot.mul(rot.mul(q_imu_cam, rot.mul(rot.conj(q_slam_cam[i0]), q_slam_cam[i1])), rot.conj(q_imu_cam))
    ts = np.concatenate([t_slam[i0], t_slam[i1]])
    out = np.empty((len(offsets_s), n))
    for g in range(0, len(offsets_s), block):
        qa = rel_ref.many(ts[None, :] + offsets_s[g:g + block, None])
        a = rot.mul(rot.conj(qa[:, :n]), qa[:, n:])
        out[g:g + block] = rot.angle_between(a, b)  # (b broadcast over the block's offsets)
    return out


def consecutive_pairs(t: np.ndarray, valid: np.ndarray, max_pair_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of consecutive valid samples at most ``max_pair_s`` apart."""
    v = np.flatnonzero(valid)
    if len(v) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    i0, i1 = v[:-1], v[1:]
    ok = (t[i1] - t[i0]) <= max_pair_s
    return i0[ok], i1[ok]
