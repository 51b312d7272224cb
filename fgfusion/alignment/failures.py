"""SLAM failures seen by the gyro: tracking losses, re-initialisations and bad poses."""

from __future__ import annotations

import numpy as np

from ..types import OrientationTrack
from .association import TrackInterpolator, as_interpolator, pair_residuals
from .result import Failures

__all__ = ["detect_slam_failures", "MAX_OUTLIER_RUN", "MAX_OUTLIER_RUN_S", "REINIT_PERSIST"]

# A run of up to 5 bad poses within 2 s that ends with a pose agreeing with the last good one is an
# outlier run (flipped / wild poses); a re-initialisation's new world must hold for 3 more samples.
# (With 1, inf, 0 this is the check as first written: the next sample alone decided, and two
# flipped poses in a row became re-initialisations.)
MAX_OUTLIER_RUN, MAX_OUTLIER_RUN_S, REINIT_PERSIST = 5, 2.0, 3


def detect_slam_failures(rel_ref: OrientationTrack | TrackInterpolator, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         jump_rad: float = np.radians(4.0), drift_rad_per_s: float = np.radians(0.5),
                         offset_s: float = 0.0, max_outlier_run: int = MAX_OUTLIER_RUN,
                         max_outlier_run_s: float = MAX_OUTLIER_RUN_S,
                         reinit_persist: int = REINIT_PERSIST) -> Failures:
    """Tracking losses, re-initialisations and bad poses, from the disagreement of consecutive
    SLAM poses with the gyro (``rel_ref``) over the same interval.

    For the last accepted sample i and the next valid j the residual angle between the SLAM's and
    the gyro's relative rotation is compared with ``jump_rad + drift_rad_per_s · (t_j − t_i)`` (the
    gyro's own drift over a long tracking loss). Above it: when one of the next
    ``max_outlier_run`` samples (within ``max_outlier_run_s`` of j) agrees with i again, j up to it
    is an **outlier run** (flipped or wild poses: marked invalid); otherwise, when the new world
    persists (j agrees with its next ``reinit_persist`` samples, each with the one before), the
    SLAM's world **jumped** (a re-initialisation): a new segment starts at j, to be aligned on its
    own; a j that neither comes back nor persists is a wild pose.

    One residual pass over the consecutive pairs; the sequential walk only visits the flagged
    ones. Each verdict looks at most at the samples named above, so it is causal once its
    ``decided_t`` (the last SLAM stamp looked at) has arrived. ``gaps``: intervals longer than 5×
    the median (tracking lost); ``breaks``: the times at which new segments start. ``rel_ref``: a
    track or the caller's :class:`~.association.TrackInterpolator` of it."""
    rel_ref = as_interpolator(rel_ref)
    t, q = slam.t, slam.quat_wxyz
    n = len(t)
    valid = slam.valid & (t + offset_s >= rel_ref.t0) & (t + offset_s <= rel_ref.t1)
    outlier = np.zeros(n, bool)
    seg = np.full(n, -1, int)
    decided = np.full(n, np.nan)
    v = np.flatnonzero(valid)
    if not len(v):
        return Failures(seg, outlier, 0, 0, 0, [], decided)
    nv = len(v)

    def bad_pairs(i0, i1):
        r = pair_residuals(rel_ref, t, q, q_imu_cam, offset_s, i0, i1)
        return r > jump_rad + drift_rad_per_s * (t[i1] - t[i0])

    def bad(a, b):  # positions in v
        return bool(bad_pairs(v[[a]], v[[b]])[0])

    bad1 = bad_pairs(v[:-1], v[1:]) if nv > 1 else np.zeros(0, bool)  # pair m: (v[m], v[m+1])
    flagged = np.flatnonzero(bad1)
    fi = 0
    cur, s_id, breaks = 0, 0, []
    seg[v[0]] = 0
    decided[v[0]] = t[v[0]]
    k = 1
    while k < nv:
        if cur == k - 1:
            # consecutive agreement up to the next flagged pair: accepted in bulk
            while fi < len(flagged) and flagged[fi] < k - 1:
                fi += 1
            m = int(flagged[fi]) if fi < len(flagged) else nv - 1
            if m >= k:
                seg[v[k:m + 1]] = s_id
                decided[v[k:m + 1]] = t[v[k:m + 1]]
                cur, k = m, m + 1
                continue
            is_bad = True  # m == k - 1: the pair (cur, k) is a flagged one
        else:
            is_bad = bad(cur, k)
        j = v[k]
        if not is_bad:
            seg[j], decided[j] = s_id, t[j]
            cur, k = k, k + 1
            continue
        # j disagrees with the last good pose: a short run of bad poses (a later one agrees again)…
        back, last = None, k
        for r in range(1, max_outlier_run + 1):
            if k + r >= nv or t[v[k + r]] - t[j] > max_outlier_run_s:
                break
            last = k + r
            if not bad(cur, k + r):
                back = k + r
                break
        if back is not None:
            outlier[v[k:back]] = True
            decided[v[k:back]] = t[v[back]]
            k = back  # accepted on the next pass (against the same good pose)
            continue
        # … or a new world, if it persists
        need = k + reinit_persist
        persists = need < nv and not bad1[k:need].any()
        last = max(last, min(need, nv - 1))
        if persists:
            s_id += 1
            breaks.append(float(t[j]))
            seg[j], decided[j] = s_id, t[v[last]]
            cur, k = k, k + 1
            continue
        outlier[j] = True  # neither back nor persisting: a wild pose
        if need < nv or reinit_persist == 0:
            decided[j] = t[v[last]]
        k += 1
    # verdicts are final in stream order: none is known before the one of an earlier sample
    undecided = np.isnan(decided)
    decided = np.maximum.accumulate(np.where(undecided, -np.inf, decided))
    decided[undecided & valid] = np.nan
    dts = np.diff(t[valid])
    gaps = int(np.sum(dts > 5 * np.median(dts))) if len(dts) > 2 else 0
    return Failures(seg, outlier, s_id + 1, int(outlier.sum()), gaps, breaks, decided)
