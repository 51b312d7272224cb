"""The initial rest of a recording: where it ends (:func:`detect_rest`) and its samples; and the one
rule for a time window's bounds (:data:`TIME_TOL_S`: :func:`count_before`, :func:`count_upto`,
:func:`upto_mask`, :func:`from_mask`, :func:`leading_mask`): a sample on a bound is in the window
whatever the clock's start. A new window or prefix cut on time stamps goes through them.

Its own module because both the calibration (:mod:`fgfusion.calibration`, which characterises the
rest) and the per-sequence facts (:mod:`fgfusion.sequence_setup`, which needs its length) use it,
and the calibration also needs :data:`fgfusion.sequence_setup.G`: with the detector in either of
them they imported each other.
"""

from __future__ import annotations

import warnings

import numpy as np

from .types import ImuData

__all__ = ["TIME_TOL_S", "causal_rest", "count_before", "count_upto", "detect_rest", "from_mask", "leading_mask", "rest_mask",
           "rest_samples", "rest_windows", "samples_within", "upto_mask"]

# a sample this close to a window's end is inside it: timestamps are sums or differences of
# floats (index / rate, less the first stamp), so a sample meant to lie exactly on the boundary
# (6.000 s after the first at 50 Hz) lands 1e-15 s either side of it depending on where the
# recording's counter started — up to 1.2e-7 s for absolute stamps (ns / 1e9 ~ 1.4e9 s: one ulp
# 2.4e-7 s, so 1e-9 or 1e-12 is no tolerance there); 1 µs is far below any IMU's period
TIME_TOL_S = 1e-6


def count_upto(t: np.ndarray, t_end):
    """How many of the (sorted) times ``t`` lie at or before ``t_end``, the boundary included up to
    :data:`TIME_TOL_S`: the same count however the clock was offset (a window's end, a prefix
    cut). An int; an array of counts for an array of ends."""
    n = np.searchsorted(t, t_end + TIME_TOL_S, side="right")
    return int(n) if np.ndim(n) == 0 else n


def count_before(t: np.ndarray, t_start):
    """How many of the (sorted) times ``t`` lie before ``t_start``, a sample on it up to
    :data:`TIME_TOL_S` not among them: the index of a window's first sample, so that
    ``t[count_before(t, a):count_upto(t, b)]`` is [a, b] with both ends included whatever the clock's
    start. An int; an array of indices for an array of starts."""
    n = np.searchsorted(t, t_start - TIME_TOL_S, side="left")
    return int(n) if np.ndim(n) == 0 else n


def upto_mask(t: np.ndarray, t_end) -> np.ndarray:
    """The times ``t`` at or before ``t_end``, the boundary included up to :data:`TIME_TOL_S` (the
    mask :func:`count_upto` counts on sorted times; ``t`` need not be sorted)."""
    return t <= t_end + TIME_TOL_S


def from_mask(t: np.ndarray, t_start) -> np.ndarray:
    """The times ``t`` at or after ``t_start``, the boundary included up to :data:`TIME_TOL_S` (the
    complement of :func:`count_before`'s samples on sorted times)."""
    return t >= t_start - TIME_TOL_S


def samples_within(t: np.ndarray, span_s: float) -> int:
    """How many of the (sorted) times ``t`` lie within ``span_s`` of the first (:func:`count_upto`)."""
    return count_upto(t, t[0] + float(span_s))


def leading_mask(t: np.ndarray, span_s: float) -> np.ndarray:
    """The (sorted) times ``t`` within ``span_s`` of the first, the end included up to
    :data:`TIME_TOL_S`: the first :func:`samples_within` of them (a recording's rest, a heading
    window from a segment's first pose)."""
    return np.arange(len(t)) < samples_within(t, span_s)


def rest_mask(t: np.ndarray, rest_s: float) -> np.ndarray:
    """The samples of the initial rest of ``rest_s`` seconds (the loaders' ``meta["rest_mask"]``): the
    :func:`leading_mask` of ``t``, as the graph's characterisation and the peers cut it."""
    return leading_mask(t, rest_s)


def rest_windows(imu: ImuData, window_s: float, max_s: float, use_mag: bool):
    """What the rest's windows are judged on: ``(w, n_max, signals)`` — the window length
    (samples), how many samples may be rest, and per signal ``(samples, σ floor, mean floor,
    σ-change floor)`` (gyro, accelerometer, and with ``use_mag`` the magnetometer's measured
    samples); None when fewer than two windows fit."""
    rate = imu.rate_hz if len(imu) > 1 else 1.0
    w = max(5, int(round(window_s * rate)))
    n_max = len(imu) if np.isinf(max_s) else min(len(imu), int(max_s * rate))
    if n_max < 2 * w:
        return None
    sig = [(imu.gyr, 1e-4, np.radians(0.2), 1e-3), (imu.acc, 1e-3, 0.02, 0.01)]
    if use_mag and imu.mag is not None:
        # floors relative to the field's norm (µT, Gauss or normalised alike); only the measured
        # samples of a slower magnetometer (the others repeat or interpolate)
        m = imu.mag if imu.mag_mask is None else np.where(imu.mag_mask[:, None], imu.mag, np.nan)
        f = float(np.nanmedian(np.linalg.norm(m[:w], axis=1))) if np.isfinite(m[:w]).any() else 1.0
        sig.append((m, 1e-3 * f, 0.02 * f, 0.005 * f))
    return w, n_max, sig


def _rest_end(imu: ImuData, window_s: float, max_s: float, use_mag: bool) -> tuple[int, int, bool] | None:
    """(end, known, departed): the rest's end (sample index), the index of the last sample the
    decision read, and whether a window departed (else the rest ran to the samples' end or
    ``max_s``); None when fewer than two windows fit.
    Windows of ``window_s`` are at rest while the gyro's and the accelerometer's (and with
    ``use_mag`` the magnetometer's) window means stay within 6σ/√n (plus a floor) of the first
    window's and their σ's within 3× the first window's; the first departing window ends it. A
    decision from the windows in time order: known once that window has arrived (a prefix)."""
    setup = rest_windows(imu, window_s, max_s, use_mag)
    if setup is None:
        return None
    w, n_max, sig = setup
    # every window after the first at once (windows k = 1..n_win: samples [k w, (k + 1) w)), then
    # the first that departs: the same decision as walking them in time order
    n_win = (n_max - w) // w
    departs = np.zeros(n_win, bool)
    for x, ref_floor, mean_floor, std_floor in sig:
        x0 = x[:w]
        m0, s0 = np.nanmean(x0, 0), np.maximum(np.nanstd(x0, 0), ref_floor)
        win = x[w:w + n_win * w].reshape(n_win, w, -1)
        if np.isnan(win).any():
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN window (column) reads as NaN
                mean, std = np.nanmean(win, 1), np.nanstd(win, 1)
        else:  # no NaN: the plain reductions, without the nan* copies
            mean, std = win.mean(1), win.std(1)
        out = (np.abs(mean - m0) > 6 * s0 / np.sqrt(w) + mean_floor).any(1) | (std > 3 * s0 + std_floor).any(1)
        departs |= out & ~np.isnan(win).all(axis=(1, 2))  # a window without samples of it says nothing
    if departs.any():
        k = int(np.argmax(departs)) + 1  # the first departing window
        return k * w, (k + 1) * w - 1, True
    end = (n_win + 1) * w
    return end, min(end, n_max) - 1, False


def detect_rest(imu: ImuData, *, window_s: float = 0.5, max_s: float = 60.0, min_s: float = 1.0) -> float:
    """Duration (s) of the initial rest: windows of ``window_s`` are at rest while the gyro's and
    the accelerometer's window means stay within 6σ/√n (plus a floor) of the first window's and
    their σ's within 3× the first window's. Returns at least ``min_s`` (the first samples)."""
    t = imu.t
    if len(imu) < 2:
        return 0.0
    found = _rest_end(imu, window_s, max_s, use_mag=False)
    if found is None:
        return float(min(t[-1] - t[0], min_s))
    return float(max(min_s, t[min(found[0], len(t) - 1)] - t[0]))


def causal_rest(imu: ImuData, rest_s: float | None = None, *, window_s: float = 0.5,
                max_s: float = 60.0) -> tuple[float, float]:
    """The initial rest as an online method can know it: ``(rest, known_at)`` in seconds from the
    first sample. The rest ends at ``rest_s`` (the protocol's, when given) or where the sensor is
    first seen to leave it — the gyro, the accelerometer or the magnetometer departs from the first
    window (a magnet brought to a board at rest changes nothing else) — whichever comes first;
    ``known_at`` is when that is decided (the departing window's end, or ``rest_s``): the online
    methods' preparation time. A recording that ends inside its rest: its whole length, known at
    its end."""
    t = imu.t
    if len(imu) < 2:
        return 0.0, 0.0
    limit = max_s if rest_s is None else min(float(rest_s), t[-1] - t[0])
    # only windows that lie inside the protocol's rest may end it (the motion after it would)
    found = _rest_end(imu.slice(0, samples_within(t, limit)), window_s, np.inf,
                      use_mag=True)
    if found is None:
        return float(limit), float(limit)
    end, known, departed = found
    if departed:
        return float(t[min(end, len(t) - 1)] - t[0]), float(t[known] - t[0])
    span = float(t[min(end, len(t) - 1)] - t[0]) if rest_s is None else limit
    return span, span


def rest_samples(imu: ImuData, rest_s: float) -> int:
    n = samples_within(imu.t, rest_s)
    if n < 10:
        raise ValueError(f"rest: {n} samples in the first {rest_s:g} s; need at least 10 at rest")
    return n
