"""The SLAM-to-IMU clock offset from the gyro's and the SLAM's relative rotations."""

from __future__ import annotations

import logging

import numpy as np

from .. import rotations as rot
from ..types import OrientationTrack
from .association import consecutive_pairs, pair_residuals
from .result import ClockOffset

log = logging.getLogger(__name__)

__all__ = ["estimate_time_offset"]


def estimate_time_offset(rel_ref: OrientationTrack, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         max_offset_s: float = 0.25, max_pair_s: float = 2.0,
                         min_rate_rad_s: float = np.radians(2.0)) -> ClockOffset:
    """The SLAM-to-IMU clock offset δ (s): the pose the SLAM stamps ``t`` is the body's at IMU
    time ``t + δ`` (Kalibr's ``timeshift_cam_imu`` sign). A 1-D search: δ minimises the summed
    squared angle between the gyro's relative rotations (``rel_ref``, e.g. :func:`gyro_track`)
    over consecutive SLAM intervals shifted by δ and the SLAM's own (a coarse 2 ms grid over
    ±``max_offset_s``, then a parabola through the best point and its neighbours, refined twice
    on a finer grid; never outside ±``max_offset_s``: an optimum at the bound is reported as
    ``at_bound`` and warned about). Intervals where the camera turns slower than
    ``min_rate_rad_s`` carry no timing information and are left out; the 10 % largest residuals
    at the optimum too (outlier poses: trimmed at the first pass's optimum, then searched again).

    ``sigma_s`` is from the cost's curvature and its residual (a Gauss-Newton variance)."""
    t = slam.t
    i0, i1 = consecutive_pairs(t, slam.valid & (t >= rel_ref.t[0] + max_offset_s)
                               & (t <= rel_ref.t[-1] - max_offset_s), max_pair_s)
    if len(i0) >= 3:
        rate = rot.angle_between(slam.quat_wxyz[i0], slam.quat_wxyz[i1]) / (t[i1] - t[i0])
        fast = rate >= min_rate_rad_s
        i0, i1 = i0[fast], i1[fast]
    if len(i0) < 5:
        raise ValueError(f"time offset: {len(i0)} SLAM intervals with rotation (> "
                         f"{np.degrees(min_rate_rad_s):.0f}°/s) inside the IMU's span; at least 5 are needed")
    q = slam.quat_wxyz

    def cost(d, i0, i1):
        r = pair_residuals(rel_ref, t, q, q_imu_cam, d, i0, i1)
        return float(np.sum(r**2))

    # the trim is made at the first pass's optimum, then the search is run again on what is kept:
    # trimmed at δ = 0 it kept the pairs whose noise cancelled the offset (a bias toward 0)
    best, _, _ = _search(lambda d: cost(d, i0, i1), max_offset_s)
    for _ in range(2):
        r = pair_residuals(rel_ref, t, q, q_imu_cam, best, i0, i1)
        keep = r <= np.quantile(r, 0.9)
        k0, k1 = i0[keep], i1[keep]
        best, curv, at_bound = _search(lambda d, a=k0, b=k1: cost(d, a, b), max_offset_s)
    n = len(k0)
    res = cost(best, k0, k1)
    sigma = float(np.sqrt(2.0 * res / max(n - 1, 1) / curv)) if curv > 0 else float("inf")
    if at_bound:
        log.warning("time offset: the best offset is at the search bound %+.3f s (the true one may be "
                    "beyond: raise max_offset_s, or give the offset)", best)
    return ClockOffset(float(best), sigma, n, float(np.sqrt(res / n)), at_bound)


def _search(cost, max_offset_s: float, step: float = 0.002) -> tuple[float, float, bool]:
    """Minimise ``cost(δ)`` over ``[−max_offset_s, max_offset_s]``: a ``step`` grid, then a parabola
    through the best point and its neighbours, refined twice on a grid 8× finer. Returns
    ``(δ, d²cost/dδ² at δ, at_bound)``; δ never leaves the interval (at a bound it stays there)."""
    grid = np.arange(-max_offset_s, max_offset_s + step / 2, step)
    grid = np.clip(grid, -max_offset_s, max_offset_s)
    c = np.array([cost(d) for d in grid])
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
        c = np.array([cost(d) for d in grid])
        j = int(np.clip(np.argmin(c), 1, len(grid) - 2))
    return float(np.clip(best, -max_offset_s, max_offset_s)), curv, False
