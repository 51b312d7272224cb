"""The initial rest of a recording: where it ends (:func:`detect_rest`) and its samples.

Its own module because both the calibration (:mod:`fgfusion.calibration`, which characterises the
rest) and the per-sequence facts (:mod:`fgfusion.sequence_setup`, which needs its length) use it,
and the calibration also needs :data:`fgfusion.sequence_setup.G`: with the detector in either of
them they imported each other.
"""

from __future__ import annotations

import numpy as np

from .types import ImuData

__all__ = ["detect_rest", "rest_samples"]


def detect_rest(imu: ImuData, *, window_s: float = 0.5, max_s: float = 60.0, min_s: float = 1.0) -> float:
    """Duration (s) of the initial rest: windows of ``window_s`` are at rest while the gyro's and
    the accelerometer's window means stay within 6σ/√n (plus a floor) of the first window's and
    their σ's within 3× the first window's. Returns at least ``min_s`` (the first samples)."""
    t = imu.t
    rate = imu.rate_hz if len(imu) > 1 else 1.0
    w = max(5, int(round(window_s * rate)))
    n_max = min(len(imu), int(max_s * rate))
    if n_max < 2 * w:
        return float(min(t[-1] - t[0], min_s)) if len(imu) > 1 else 0.0
    g0, a0 = imu.gyr[:w], imu.acc[:w]
    gm, gs = g0.mean(0), np.maximum(g0.std(0), 1e-4)
    am, as_ = a0.mean(0), np.maximum(a0.std(0), 1e-3)
    end = w
    for s in range(w, n_max - w + 1, w):
        g, a = imu.gyr[s:s + w], imu.acc[s:s + w]
        tol_g = 6 * gs / np.sqrt(w) + np.radians(0.2)
        tol_a = 6 * as_ / np.sqrt(w) + 0.02
        if (np.abs(g.mean(0) - gm) > tol_g).any() or (np.abs(a.mean(0) - am) > tol_a).any() \
                or (g.std(0) > 3 * gs + 1e-3).any() or (a.std(0) > 3 * as_ + 0.01).any():
            break
        end = s + w
    return float(max(min_s, t[min(end, len(t) - 1)] - t[0]))


def rest_samples(imu: ImuData, rest_s: float) -> int:
    n = int(np.searchsorted(imu.t, imu.t[0] + rest_s, side="right"))
    if n < 10:
        raise ValueError(f"rest: {n} samples in the first {rest_s:g} s; need at least 10 at rest")
    return n
