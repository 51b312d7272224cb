"""The online graph modes on a recording with a SLAM stream are causal by construction: the clock
offset, the failure check and the camera-mount decision use only what has arrived (fixed-lag: what
lies within its lag). Proven by cutting the future off (issue 23 item 4, issue 24 item 1)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams, smooth
from fgfusion.types import OrientationTrack

VISLAM = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"


@pytest.fixture(scope="module")
def euroc(data_root, data):
    from fgfusion.bench import load_sequences
    for rel in ("euroc_v101_micro/mav0/imu0/data.csv", VISLAM):
        data(rel)
    seq = load_sequences([f"euroc:{data_root / 'euroc_v101_micro'}:truth_tilt_fix=true"],
                         slam_file=str(data_root / VISLAM), slam_pose="body")[0]
    assert "sim" not in seq.meta  # the recording profile: offset search and failure check are on
    return seq


def _cut(seq, t_cut):
    n = int(np.searchsorted(seq.imu.t, t_cut, side="right"))
    s = seq.slam
    keep = s.t <= t_cut
    slam = OrientationTrack(s.t[keep], s.quat_wxyz[keep], None if s.cov is None else s.cov[keep], s.frame,
                            s.valid[keep], {}, s.name)
    truth = seq.truth.subset(seq.truth.t <= t_cut) if seq.truth is not None else None
    return replace(seq, imu=seq.imu.slice(0, n), slam=slam, truth=truth)


def _flip(seq, idx):
    s = seq.slam
    q = s.quat_wxyz.copy()
    for i in idx:
        q[i] = rot.mul(q[i], rot.exp(np.array([np.pi, 0.0, 0.0])))
    return replace(seq, slam=OrientationTrack(s.t, q, s.cov, s.frame, s.valid, dict(s.extras), s.name))


@pytest.mark.parametrize("mode,pose,jump", [("isam2", "body", True), ("isam2", "unknown", True),
                                            ("fixed_lag", "body", False)])
def test_online_states_before_a_cut_do_not_change(euroc, mode, pose, jump):
    """Two flipped poses (and in iSAM2 a re-initialisation; fixed-lag fails on one before and after
    this change: GTSAM's indeterminate system, left to the graph's own issue) in the real VI-SLAM
    stream, the clock offset estimated ('auto' on a recording), the mount estimated (pose
    unknown): the states the mode reported before the cut are those of the uncut run."""
    seq = _flip(euroc, (60, 61))
    s = seq.slam
    q = s.quat_wxyz.copy()
    if jump:
        q[100:] = rot.mul(np.broadcast_to(rot.exp(np.array([0.3, -0.2, 0.9])), q[100:].shape), q[100:])
    seq = replace(seq, slam=OrientationTrack(s.t, q, s.cov, s.frame, s.valid, dict(s.extras), s.name),
                  meta=dict(seq.meta, slam_pose=pose))
    p = SmootherParams(covariance=False)
    full = smooth(seq, p, mode)
    al = full.track.alignment
    assert al.world_to_nav == "graph variable"  # the SLAM is used at all
    assert "time_offset_sigma_s" in al.info      # the offset was estimated (from the prefix)
    assert al.outlier[60] and al.outlier[61]
    if jump:
        assert al.segment[100] == al.segment[99] + 1
    t_ready = al.info["prepared_at_s"]
    if pose == "body":
        assert t_ready < s.t[60]  # offset ready before the flips (the mount needs no fit)
    reach = 0.0 if mode == "isam2" else p.lag_s
    cuts = [t for t in (s.t[61] + 0.05, s.t[100] + 0.3, t_ready + 3.0, s.t[120]) if t > t_ready]
    assert len(cuts) >= 2
    for t_cut in cuts:  # inside the flipped run, just after the jump, after the preparation, later
        cut = smooth(_cut(seq, t_cut), p, mode)
        tk = cut.keyframe_t
        k = int(np.searchsorted(tk, tk[-1] - reach - 0.05)) - 1
        d = np.degrees(rot.angle_between(full.keyframe_quat_wxyz[:k], cut.keyframe_quat_wxyz[:k]))
        assert d.max() < 1e-4, (mode, pose, t_cut, d.max())  # round-off only; a leak is >> 1e-3°
