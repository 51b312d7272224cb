"""The SLAM failure check (fgfusion.alignment.failures): the vectorised walk gives the loop's
verdicts, and short runs of bad poses are outliers, not re-initialisations."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_all_real

from fgfusion import alignment, datasets
from fgfusion import rotations as rot
from fgfusion.alignment.association import TrackInterpolator, pair_residuals
from fgfusion.types import OrientationTrack

VISLAM = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"
IDENTITY = np.array([1.0, 0, 0, 0])
JUMP, DRIFT = np.radians(4.0), np.radians(0.5)  # the check's defaults


def _loop_reference(rel_ref, slam, q_imu_cam, jump_rad=JUMP, drift_rad_per_s=DRIFT,
                    offset_s=0.0):
    """The check as it was written before it was vectorised (one residual per visited pair, the
    next sample decides outlier vs re-initialisation): the independent implementation."""
    t, q = slam.t, slam.quat_wxyz
    n = len(t)
    valid = slam.valid & (t + offset_s >= rel_ref.t[0]) & (t + offset_s <= rel_ref.t[-1])
    outlier = np.zeros(n, bool)
    v = list(np.flatnonzero(valid))
    seg = np.full(n, -1, int)
    rel_at = TrackInterpolator(rel_ref)  # built once for the many pairs

    def bad(i, j):
        r = pair_residuals(rel_at, t, q, q_imu_cam, offset_s, np.array([i]), np.array([j]))[0]
        return r > jump_rad + drift_rad_per_s * (t[j] - t[i])

    cur, s_id, breaks = v[0], 0, []
    seg[cur] = 0
    k = 1
    while k < len(v):
        j = v[k]
        if not bad(cur, j):
            seg[j], cur, k = s_id, j, k + 1
            continue
        nxt = v[k + 1] if k + 1 < len(v) else None
        if nxt is not None and not bad(cur, nxt):
            outlier[j] = True
            k += 1
            continue
        s_id += 1
        breaks.append(float(t[j]))
        seg[j], cur, k = s_id, j, k + 1
    return seg, outlier, breaks


@pytest.fixture(scope="module")
def euroc(data_root, data):
    return load_all_real(data_root, data, VISLAM)


def _gyro(seq):
    from fgfusion.graph.params import SmootherParams, characterise
    bias = characterise(seq, SmootherParams().resolved(seq)).gyro_bias_rad_s
    return alignment.gyro_track(seq.imu.t, seq.imu.gyr, bias)


def _spoiled(s, rng):
    """Jumps, flipped single poses, pairs of them and wild poses at random places."""
    q = s.quat_wxyz.copy()
    n = len(q)
    for i in rng.choice(np.arange(5, n - 5), size=6, replace=False):
        q[i:] = rot.mul(np.broadcast_to(rot.exp(rng.normal(0, 0.5, 3)), q[i:].shape), q[i:])
    for i in rng.choice(np.arange(5, n - 5), size=8, replace=False):
        q[i:i + rng.integers(1, 3)] = rot.mul(q[i:i + 1], rot.exp(rng.normal(0, 1.0, 3)))
    return OrientationTrack(s.t, rot.normalize(q), frame=s.frame, valid=s.valid, name="slam")


def _same_as_loop(gyro, slam, q_ic, offset=0.0):
    fd = alignment.detect_slam_failures(gyro, slam, q_ic, offset_s=offset, max_outlier_run=1,
                                        reinit_persist=0)
    seg, out, breaks = _loop_reference(gyro, slam, q_ic, offset_s=offset)
    np.testing.assert_array_equal(fd.segment, seg)
    np.testing.assert_array_equal(fd.outlier, out)
    assert fd.breaks == breaks
    return fd


def test_vectorised_check_gives_the_loops_flags_on_a_real_stream(euroc):
    gyro = _gyro(euroc)
    fd = _same_as_loop(gyro, euroc.slam, IDENTITY)
    assert fd.segments == 1 and fd.outliers == 0
    rng = np.random.default_rng(3)
    for _ in range(3):
        fd = _same_as_loop(gyro, _spoiled(euroc.slam, rng), IDENTITY, offset=0.01)
        assert fd.segments > 1 and fd.outliers > 0  # the spoiling is seen at all
    # a wrong convention (xyzw read as wxyz): nearly every pair flagged
    s = euroc.slam
    swapped = OrientationTrack(s.t, rot.normalize(s.quat_wxyz[:, [1, 2, 3, 0]]), frame=s.frame, name="slam")
    fd = _same_as_loop(gyro, swapped, IDENTITY)
    assert fd.segments + fd.outliers > 0.2 * len(s)


def test_vectorised_check_gives_the_loops_flags_on_a_simulated_stream():
    seq = datasets.load("sim:thesis:seed=2")[0]
    q_ic = seq.meta["sim"]["q_imu_cam_wxyz"]
    gyro = _gyro(seq)
    _same_as_loop(gyro, seq.slam, q_ic)
    _same_as_loop(gyro, _spoiled(seq.slam, np.random.default_rng(5)), q_ic)


def _flipped(s, idx):
    q = s.quat_wxyz.copy()
    flip = rot.exp(np.array([np.pi, 0.0, 0.0]))
    for i in idx:
        q[i] = rot.mul(q[i], flip)
    return OrientationTrack(s.t, rot.normalize(q), frame=s.frame, valid=s.valid, name="slam")


@pytest.mark.parametrize("idx", [(40,), (40, 41), (40, 41, 42)])
def test_a_short_run_of_flipped_poses_is_an_outlier_run(euroc, idx):
    """Poses 40 and 41 of the VI-SLAM run flipped: two outliers, one segment (it gave three
    re-initialisations: '4 segments' on the bench's slam: line)."""
    gyro = _gyro(euroc)
    bad = _flipped(euroc.slam, idx)
    fd = alignment.detect_slam_failures(gyro, bad, IDENTITY)
    assert fd.segments == 1 and fd.breaks == []
    assert fd.outliers == len(idx) and fd.outlier[list(idx)].all()
    al = alignment.align(gyro, bad, q_imu_cam_wxyz=IDENTITY, camera_to_imu="identity", world=False)
    assert "segments" not in al.summary() and f"{len(idx)} outlier poses" in al.summary()


def test_a_reinitialisation_needs_the_new_world_to_persist(euroc):
    """A jump at 80 that stays is a re-initialisation (decided once 3 more samples agree with it);
    the same jump undone after 2 samples is an outlier run."""
    gyro = _gyro(euroc)
    s = euroc.slam
    jump = rot.exp(np.array([0.3, -0.2, 0.9]))
    q = s.quat_wxyz.copy()
    q[80:] = rot.mul(np.broadcast_to(jump, q[80:].shape), q[80:])
    fd = alignment.detect_slam_failures(gyro, OrientationTrack(s.t, q, frame=s.frame), IDENTITY)
    assert fd.segments == 2 and fd.breaks == [pytest.approx(s.t[80])] and fd.outliers == 0
    # its verdict waited for the run window (5 samples) and the new world's persistence (3)
    assert fd.decided_t[80] == pytest.approx(s.t[85]) and fd.decided_t[79] == pytest.approx(s.t[79])
    q = s.quat_wxyz.copy()
    q[80:82] = rot.mul(np.broadcast_to(jump, q[80:82].shape), q[80:82])
    fd = alignment.detect_slam_failures(gyro, OrientationTrack(s.t, q, frame=s.frame), IDENTITY)
    assert fd.segments == 1 and fd.outliers == 2 and fd.outlier[80:82].all()
