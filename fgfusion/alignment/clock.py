"""The SLAM-to-IMU clock offset from the gyro's and the SLAM's relative rotations."""

from __future__ import annotations

import numpy as np

from .. import rotations as rot
from ..types import OrientationTrack
from .association import consecutive_pairs, pair_residuals
from .result import ClockOffset

__all__ = ["estimate_time_offset"]


def estimate_time_offset(rel_ref: OrientationTrack, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         max_offset_s: float = 0.25, max_pair_s: float = 2.0,
                         min_rate_rad_s: float = np.radians(2.0)) -> ClockOffset:
    """The SLAM-to-IMU clock offset δ (s): the pose the SLAM stamps ``t`` is the body's at IMU
    time ``t + δ`` (Kalibr's ``timeshift_cam_imu`` sign). A 1-D search: δ minimises the summed
    squared angle between the gyro's relative rotations (``rel_ref``, e.g. :func:`gyro_track`)
    over consecutive SLAM intervals shifted by δ and the SLAM's own (a coarse 2 ms grid over
    ±``max_offset_s``, then a parabola through the best point and its neighbours, refined twice
    on a finer grid). Intervals where the camera turns slower than ``min_rate_rad_s`` carry no
    timing information and are left out; the 10 % largest residuals too (outlier poses).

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
    r0 = pair_residuals(rel_ref, t, slam.quat_wxyz, q_imu_cam, 0.0, i0, i1)
    keep = r0 <= np.quantile(r0, 0.9)
    i0, i1 = i0[keep], i1[keep]

    def cost(d):
        r = pair_residuals(rel_ref, t, slam.quat_wxyz, q_imu_cam, d, i0, i1)
        return float(np.sum(r**2))

    step = 0.002
    grid = np.arange(-max_offset_s, max_offset_s + step / 2, step)
    for _ in range(3):
        c = np.array([cost(d) for d in grid])
        j = int(np.clip(np.argmin(c), 1, len(grid) - 2))
        c0, c1, c2 = c[j - 1], c[j], c[j + 1]
        den = c0 - 2 * c1 + c2
        best = grid[j] + (0.5 * step * (c0 - c2) / den if den > 0 else 0.0)
        step /= 8
        grid = best + step * np.arange(-8, 9)
    curv = den / (8 * step) ** 2  # d²cost/dδ² at the optimum (the last grid's step before /8)
    n = len(i0)
    res = cost(best)
    sigma = float(np.sqrt(2.0 * res / max(n - 1, 1) / curv)) if curv > 0 else float("inf")
    return ClockOffset(float(best), sigma, n, float(np.sqrt(res / n)))
