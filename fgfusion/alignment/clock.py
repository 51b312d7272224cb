"""The SLAM-to-IMU clock offset from the gyro's and the SLAM's relative rotations."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import rotations as rot
from ..rest import from_mask, upto_mask
from ..types import OrientationTrack
from .association import (
    TrackInterpolator,
    as_interpolator,
    consecutive_pairs,
    lag_pairs,
    pair_residuals_at_offsets,
)
from .result import ClockOffset

log = logging.getLogger(__name__)

__all__ = ["estimate_time_offset", "running_time_offset", "RunningOffset", "offset_pair_s", "DENSE_PAIR_S"]

# the offset search's interval on a dense stream (s; offset_pair_s): one SLAM sample paired with the
# first at least this later where the stream's median interval is below half of it
DENSE_PAIR_S = 0.5


def offset_pair_s(t: np.ndarray, pair_s: float = DENSE_PAIR_S) -> float:
    """The intervals the clock offset search compares on a SLAM stream stamped ``t`` (its valid
    samples), the one rule of the batch search (:func:`estimate_time_offset`'s default: fg-batch,
    the fusion models, :func:`~.pipeline.align`) and the running one (:func:`running_time_offset`):
    ``pair_s`` on a dense stream (median interval below ``pair_s``/2: a 10–30 Hz tracker's), 0
    (consecutive samples) on a sparser one (a keyframe-rate stream's ~0.65 s intervals are that long
    already; merged where shorter, there are too few)."""
    return float(pair_s) if len(t) > 1 and np.median(np.diff(t)) < pair_s / 2 else 0.0


def estimate_time_offset(rel_ref: OrientationTrack | TrackInterpolator, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         max_offset_s: float = 0.25, max_pair_s: float = 2.0,
                         min_rate_rad_s: float = np.radians(2.0), around_s: float | None = None,
                         half_width_s: float | None = None, warn: bool = True,
                         memo: dict | None = None, pair_s: float | None = None) -> ClockOffset:
    """The SLAM-to-IMU clock offset δ (s): the pose the SLAM stamps ``t`` is the body's at IMU
    time ``t + δ`` (Kalibr's ``timeshift_cam_imu`` sign). A 1-D search: δ minimises the summed
    squared angle between the gyro's relative rotations (``rel_ref``, e.g. :func:`gyro_track`)
    over consecutive SLAM intervals shifted by δ and the SLAM's own (a coarse 2 ms grid over
    ±``max_offset_s``, then a parabola through the best point and its neighbours, refined twice
    on a finer grid; never outside ±``max_offset_s``: an optimum at the bound is reported as
    ``at_bound`` and warned about). Intervals where the camera turns slower than
    ``min_rate_rad_s`` carry no timing information and are left out; the 10 % largest residuals
    at the optimum too (outlier poses: trimmed at the first pass's optimum, then searched again).

    ``pair_s``: 0 compares consecutive SLAM samples; > 0 pairs each sample with the first at
    least ``pair_s`` later (overlapping intervals); None (default): :func:`offset_pair_s` of the
    valid samples' stamps (DENSE_PAIR_S on a dense stream, else 0). An interval's
    timing signal is the change of rate across it (≈ angular acceleration × its length), its
    noise the SLAM's jitter and the gyro's noise at its two ends, whatever its length: a slowly
    accelerating motion seen at 10–30 Hz (sim:thesis) is noise-dominated over consecutive samples.

    ``sigma_s`` is from the cost's curvature and its residual (a Gauss-Newton variance), inflated
    by √(the intervals' mean overlap) when they overlap (``pair_s`` > 0: their residuals share
    samples; consecutive intervals: 1).
    ``around_s``/``half_width_s``: search only ``around_s ± half_width_s`` (inside the bounds; a
    re-run that starts from an earlier estimate, :func:`running_time_offset`). ``rel_ref``: a
    track, or the caller's :class:`~.association.TrackInterpolator` of it (built once when the
    caller also checks failures or fits the hand-eye against it).

    Each grid is evaluated for all its offsets in one numpy pass
    (:func:`~.association.pair_residuals_at_offsets`); the coarse grid's residuals of every pair
    once, the trimmed passes summing the kept pairs' (the same residuals). ``memo``: the caller's
    dict, kept across calls on growing prefixes of one stream (:func:`running_time_offset`): a
    pair's coarse-grid residuals, computed once per mount, are reused by the later calls (they
    depend only on the pair, the mount and the grid)."""
    rel_ref = as_interpolator(rel_ref)
    t = slam.t
    if pair_s is None:
        pair_s = offset_pair_s(t[slam.valid])
    # the samples whose interval shifted by up to ±max_offset_s lies inside the gyro's span (the ends'
    # up to TIME_TOL_S: the same intervals whatever the clock's start)
    inside = from_mask(t, rel_ref.t0 + max_offset_s) & upto_mask(t, rel_ref.t1 - max_offset_s)
    i0, i1 = _intervals(t, slam.valid & inside, max_pair_s, pair_s)
    if len(i0) >= 3:
        rate = rot.angle_between(slam.quat_wxyz[i0], slam.quat_wxyz[i1]) / (t[i1] - t[i0])
        fast = rate >= min_rate_rad_s
        i0, i1 = i0[fast], i1[fast]
    if len(i0) < 5:
        raise ValueError(f"time offset: {len(i0)} SLAM intervals with rotation (> "
                         f"{np.degrees(min_rate_rad_s):.0f}°/s) inside the IMU's span; at least 5 are needed")
    q = slam.quat_wxyz
    q_imu_cam = np.asarray(q_imu_cam, float)
    stamps = t[i0]  # a pair's key across the calls of one memo: its first sample's stamp (one pair each)

    def residuals(d, keep):
        return pair_residuals_at_offsets(rel_ref, t, q, q_imu_cam, d, i0[keep], i1[keep])

    grids: dict = {}  # this call's coarse grids: the residuals of every pair (the trims drop columns)

    def coarse(d):
        key = d.tobytes()
        if key not in grids:
            if memo is None:
                grids[key] = residuals(d, slice(None))
            else:
                grids[key] = _memo_residuals(memo, (q_imu_cam.tobytes(), key, pair_s), stamps, residuals, d)
        return grids[key]

    def costs(d, keep, is_coarse=False):
        R = coarse(d)[:, keep] if is_coarse else residuals(d, keep)
        return np.sum(R**2, axis=1)

    # the trim is made at the first pass's optimum, then the search is run again on what is kept:
    # trimmed at δ = 0 it kept the pairs whose noise cancelled the offset (a bias toward 0)
    lo, hi = -max_offset_s, max_offset_s
    if around_s is not None and half_width_s is not None:
        lo, hi = max(lo, around_s - half_width_s), min(hi, around_s + half_width_s)
    every = np.ones(len(i0), bool)
    best, _, _ = _search(lambda d, c=False: costs(d, every, c), max_offset_s, lo=lo, hi=hi)
    for _ in range(2):
        r = residuals(np.array([best]), every)[0]
        keep = r <= np.quantile(r, 0.9)
        best, curv, at_bound = _search(lambda d, c=False, k=keep: costs(d, k, c), max_offset_s, lo=lo, hi=hi)
    # at the edge of a narrowed search (not of ±max_offset_s): the offset moved, search it all again
    if at_bound and (lo > -max_offset_s or hi < max_offset_s) and abs(best) < max_offset_s - 1e-9:
        return estimate_time_offset(rel_ref, slam, q_imu_cam, max_offset_s=max_offset_s, max_pair_s=max_pair_s,
                                    min_rate_rad_s=min_rate_rad_s, warn=warn, memo=memo, pair_s=pair_s)
    n = int(keep.sum())
    res = float(costs(np.array([best]), keep)[0])
    sigma = float(np.sqrt(2.0 * res / max(n - 1, 1) / curv)) if curv > 0 else float("inf")
    if pair_s > 0:  # overlapping intervals: how many start, on average, inside one of them
        a, b = t[i0[keep]], t[i1[keep]]
        sigma *= float(np.sqrt(np.mean(np.searchsorted(a, b, side="left") - np.arange(len(a)))))
    if at_bound and warn:
        log.warning("time offset: the best offset is at the search bound %+.3f s (the true one may be "
                    "beyond: raise max_offset_s, or give the offset)", best)
    return ClockOffset(float(best), sigma, n, float(np.sqrt(res / n)), at_bound)


def _intervals(t: np.ndarray, valid: np.ndarray, max_pair_s: float, pair_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The SLAM intervals the search compares: consecutive valid samples (``pair_s`` 0), or each
    valid sample with the first valid one at least ``pair_s`` later; at most ``max_pair_s`` long.
    A pair depends only on samples up to its second: the same in every prefix that holds it."""
    if pair_s <= 0:
        return consecutive_pairs(t, valid, max_pair_s)
    v = np.flatnonzero(valid)
    a, b = lag_pairs(t[v], pair_s)
    i0, i1 = v[a], v[b]
    ok = (t[i1] - t[i0]) <= max_pair_s
    return i0[ok], i1[ok]


def _memo_residuals(memo: dict, key, stamps: np.ndarray, residuals, d: np.ndarray) -> np.ndarray:
    """The coarse grid's residuals of the pairs keyed by ``stamps`` (increasing), those already in
    ``memo[key]`` (from an earlier prefix) reused, the rest computed and added."""
    have_t, have_R = memo.get(key, (np.zeros(0), np.zeros((len(d), 0))))
    pos = np.searchsorted(have_t, stamps)
    known = (pos < len(have_t)) & (have_t[np.minimum(pos, len(have_t) - 1)] == stamps) if len(have_t) else \
        np.zeros(len(stamps), bool)
    R = np.empty((len(d), len(stamps)))
    R[:, known] = have_R[:, pos[known]]
    new = ~known
    if new.any():
        R[:, new] = residuals(d, new)
        all_t = np.concatenate([have_t, stamps[new]])
        order = np.argsort(all_t, kind="stable")
        memo[key] = (all_t[order], np.concatenate([have_R, R[:, new]], axis=1)[:, order])
    return R


def _search(cost, max_offset_s: float, step: float = 0.002, lo: float | None = None,
            hi: float | None = None) -> tuple[float, float, bool]:
    """Minimise ``cost`` over ``[lo, hi]`` (default ``±max_offset_s``): a ``step`` grid, then a
    parabola through the best point and its neighbours, refined twice on a grid 8× finer. ``cost``
    takes an array of offsets and returns their costs (a grid in one call; ``cost(grid, True)``
    for the coarse grid, the one a caller may keep residuals of). Returns ``(δ,
    d²cost/dδ² at δ, at_bound)``; δ never leaves ``±max_offset_s`` (at a bound it stays there)."""
    lo = -max_offset_s if lo is None else lo
    hi = max_offset_s if hi is None else hi
    grid = np.clip(np.arange(lo, hi + step / 2, step), lo, hi)
    c = np.asarray(cost(grid, True), float)
    j = int(np.argmin(c))
    if j in (0, len(grid) - 1):
        jj = 1 if j == 0 else len(grid) - 2
        den = c[jj - 1] - 2 * c[jj] + c[jj + 1]
        return float(grid[j]), den / step**2, True
    best, den = float(grid[j]), 0.0
    for _ in range(3):
        c0, c1, c2 = c[j - 1], c[j], c[j + 1]
        den = c0 - 2 * c1 + c2
        best = float(grid[j] + (0.5 * step * (c0 - c2) / den if den > 0 else 0.0))
        best = float(np.clip(best, grid[j - 1], grid[j + 1]))
        curv = den / step**2
        step /= 8
        grid = np.clip(best + step * np.arange(-8, 9), -max_offset_s, max_offset_s)
        c = np.asarray(cost(grid), float)
        j = int(np.clip(np.argmin(c), 1, len(grid) - 2))
    return float(np.clip(best, -max_offset_s, max_offset_s)), curv, False


@dataclass(frozen=True)
class RunningOffset:
    """The clock offset as known over time (:func:`running_time_offset`): estimate j was made at
    IMU time ``t_known[j]`` from the data up to it. ``at(t)`` gives, per time, the latest
    estimate known by then (``offset_s``, ``sigma_s``, ``t_known``), and the prior (0, its σ,
    −inf) before the first; with ``wait_s`` a time up to ``wait_s`` before the first estimate
    takes that one, known from its ``t_known`` (a consumer that waits for the first estimate
    rather than use a pose stamped with the prior's offset: causal, the pose joins late)."""

    t_known: np.ndarray
    offset_s: np.ndarray
    sigma_s: np.ndarray
    pairs: np.ndarray
    prior_sigma_s: float

    def at(self, t: np.ndarray, wait_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, float)
        j = np.searchsorted(self.t_known, t, side="right") - 1
        if len(self.t_known) and wait_s > 0:
            j = np.where((j < 0) & (self.t_known[0] - t <= wait_s), 0, j)
        have = j >= 0
        jj = np.maximum(j, 0)
        off = np.where(have, self.offset_s[jj] if len(self.offset_s) else 0.0, 0.0)
        sig = np.where(have, self.sigma_s[jj] if len(self.sigma_s) else self.prior_sigma_s, self.prior_sigma_s)
        tk = np.where(have, self.t_known[jj] if len(self.t_known) else -np.inf, -np.inf)
        return off, sig, tk

    def table(self) -> list[tuple[float, float, float, int]]:
        """``(t_known, offset_s, sigma_s, pairs)`` per estimate (for reports)."""
        return [(float(a), float(b), float(c), int(d)) for a, b, c, d in
                zip(self.t_known, self.offset_s, self.sigma_s, self.pairs)]


def running_time_offset(rel_ref: OrientationTrack | TrackInterpolator, slam: OrientationTrack, q_imu_cam, *,
                        max_offset_s: float = 0.25, prior_sigma_s: float = 0.05, first_s: float = 1.0,
                        growth: float = 1.25, sigma_floor_s: float = 0.5e-3, min_pairs: int = 30,
                        max_sigma_s: float = 0.01, pair_s: float = DENSE_PAIR_S) -> RunningOffset:
    """:func:`estimate_time_offset` re-run as SLAM poses arrive (causal): at IMU times
    ``T_j = t_0 + max_offset_s + first_s·growth^j`` (t_0 the SLAM's first stamp), each from the gyro
    up to T_j and the SLAM samples stamped up to ``T_j − max_offset_s`` (so every shifted interval
    lies inside the gyro data known), until the stream ends. A geometric schedule: the estimate
    settles fast at first and is refreshed ever less often (a re-run from a firm estimate, σ ≤ 2 ms
    from ≥ 100 intervals, searches ±10σ around it, never less than ±20 ms; else all of ±max_offset_s). Before the first estimate (too few turning intervals) the
    offset is the prior: 0 ± ``prior_sigma_s``; each estimate's σ is at least ``sigma_floor_s``.
    An estimate is taken once it is settled: ``min_pairs`` turning intervals, inside the bounds,
    σ below ``max_sigma_s`` (the search's warning about the bound is quiet until then; a
    keyframe-rate stream's first estimates from 16 intervals were 0.24 s off at σ 24 ms).
    ``q_imu_cam``: the mount, or a function of T giving the mount known then (None: none yet, no
    estimate at T). ``rel_ref``: a
    track, or the caller's :class:`~.association.TrackInterpolator` of it.

    ``pair_s``: on a dense stream (median interval below ``pair_s``/2 in the poses so far) the
    search compares intervals of at least this length (overlapping, one from each SLAM sample;
    :func:`estimate_time_offset`); a sparser one, consecutive samples. Over consecutive samples sim:thesis read as a
    recording (10–30 Hz, 0.2° jitter, minimum-jerk turns of ≤ 6°/s², 20 s of rest whose jitter
    passes the 2°/s gate) read −58.7 / −18.7 / −31.5 ms at 45 / 56 / 65 s at a claimed σ of 2 ms,
    the offset there −20 ms (one IMU period: its forward-stamped gyro integrated backward); over
    0.5 s −18.7 / −18.8 / −20.3 ms. EuRoC's camera-rate runs (20 Hz, brisk) stay within 1 ms of
    fg-batch's −52.5 ms after 30 s of SLAM (consecutive: 0.1 ms)."""
    mount = q_imu_cam if callable(q_imu_cam) else (lambda T: q_imu_cam)
    t = slam.t
    v = slam.valid
    if not v.any():
        return RunningOffset(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, int), prior_sigma_s)
    t0 = float(t[v][0])
    rel_at = as_interpolator(rel_ref)
    t_end = float(min(t[v][-1] + max_offset_s, rel_at.t1))
    times, d = [], first_s
    while t0 + max_offset_s + d < t_end:
        times.append(t0 + max_offset_s + d)
        d *= growth
    times.append(t_end)
    out_t, out_d, out_s, out_n = [], [], [], []
    prev = None
    # incremental: one interpolator of the gyro track, each re-run on what has arrived by T
    # (``upto``), and the pairs' coarse-grid residuals kept across the re-runs (a pair's are the
    # same in every prefix holding it: ~14 k residual passes over every pair so far took ~15 s
    # of CPU on a 20 Hz EuRoC run)
    memo: dict = {}
    for T in times:
        past = v & upto_mask(t, T - max_offset_s)  # (the pose on the bound, whatever the clock's start)
        if past.sum() < 6:
            continue
        q_T = mount(T)
        if q_T is None:
            continue  # no mount known yet (an unchecked provisional one)
        rel = rel_at.upto(T)
        # long intervals for a dense stream only: a keyframe-rate one's (EuRoC's ~0.65 s) are that
        # long already, and merged where shorter its first estimate came 25 s later (too few pairs)
        ps = offset_pair_s(t[past], pair_s)
        try:
            if prev is None or prev.sigma_s > 2e-3 or prev.pairs < 100:  # a narrowed search only from a firm one
                est = estimate_time_offset(rel, slam.subset(past), q_T, max_offset_s=max_offset_s, warn=False,
                                           memo=memo, pair_s=ps)
            else:
                est = estimate_time_offset(rel, slam.subset(past), q_T, max_offset_s=max_offset_s,
                                           around_s=prev.offset_s, half_width_s=max(0.02, 10 * prev.sigma_s),
                                           warn=False, memo=memo, pair_s=ps)
        except ValueError:
            continue  # too few turning intervals yet
        if not np.isfinite(est.sigma_s) or est.at_bound or est.pairs < min_pairs or est.sigma_s > max_sigma_s:
            continue  # not settled yet: an optimum at the bound, too few pairs, or vaguer than the prior
        prev = est
        out_t.append(T)
        out_d.append(est.offset_s)
        out_s.append(max(est.sigma_s, sigma_floor_s))
        out_n.append(est.pairs)
    return RunningOffset(np.array(out_t), np.array(out_d), np.array(out_s), np.array(out_n, int), prior_sigma_s)
