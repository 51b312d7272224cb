"""A gravity-aligned SLAM world's vertical is tilt information (issue 30 item 2, camera-rate run 4's
world-fixed tilt floor): the graph holds the SLAM world's z on the nav vertical (A's tilt) where the
source says its world is gravity-aligned (a VI-SLAM's, VIO's), and leaves it free for a visual
SLAM's, whose vertical is its first camera frame's. On EuRoC V1_01 the accelerometer's "up" in
flight is off by a body-fixed ~0.5° (it turns with the heading; the truth's kinematic acceleration
has a zero mean), which the gyro-stiff graph took as a world tilt (the flight's heading average,
−0.33° about nav x in every graph mode); the VI-SLAM's world is level to ~0.05°."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from conftest import load_all_real

from fgfusion import estimators, metrics
from fgfusion import rotations as rot
from fgfusion.alignment.rotation_fit import world_tilt
from fgfusion.graph import SmootherParams
from fgfusion.graph.builder import GraphBuilder, akey
from fgfusion.graph.problem import Problem

KEYFRAME_RATE = "trajectories/rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt"


@pytest.fixture(scope="module")
def keyframe_run(data_root, data):
    return load_all_real(data_root, data, KEYFRAME_RATE)


def _tilt_deg(track) -> float:
    return float(np.degrees(world_tilt(track.alignment.q_nav_slam_wxyz)[0]))


@pytest.mark.parametrize("method", ["fg-batch", "fg-isam2", "fg-fixed-lag"])
def test_gravity_aligned_world_stays_level(keyframe_run, method):
    """Old code (A's tilt under its 0.5 rad prior only): the final A tilted 0.27° (fg-batch), 0.35°
    (fg-isam2) as the graph's world followed the accelerometer's; now the SLAM's vertical holds it
    (σ 0.03°; fg-fixed-lag once the poses fill its window), and the mean tilt error about nav x
    shrinks (old −0.33°)."""
    track = estimators.run(method, keyframe_run)
    assert _tilt_deg(track) < 0.1
    slam = estimators.run("slam", keyframe_run, sync="own-time")
    span = (keyframe_run.truth.t >= slam.t[0]) & (keyframe_run.truth.t <= slam.t[-1])
    sc = metrics.score(track, keyframe_run.truth, span, align_heading=True)
    q, _, inside = metrics.resample(track, keyframe_run.truth.t)
    use = span & inside
    e = rot.log(metrics.error_quaternion(metrics.rotate_heading(q[use], np.radians(sc.heading_offset_deg)),
                                         keyframe_run.truth.quat_wxyz[use]))
    assert abs(np.degrees(e[:, 0].mean())) < 0.25
    if method == "fg-isam2":  # old code 1.217° (its C went 12° off at the join with a level A and a loose mount)
        assert sc.total_rmse_deg < 1.0


def test_visual_slam_world_left_free(keyframe_run):
    """A world said not to be gravity-aligned (a visual SLAM's) gets no tilt factor: the same run as
    with the factor off, bit for bit."""
    free = replace(keyframe_run, meta={**keyframe_run.meta, "slam_gravity": "free"})
    a = estimators.run("fg-batch", free)
    b = estimators.run("fg-batch", free, slam_world_tilt_sigma_rad=0.0)
    assert np.array_equal(a.quat_wxyz, b.quat_wxyz)
    on = estimators.run("fg-batch", keyframe_run)
    assert not np.array_equal(a.quat_wxyz, on.quat_wxyz)


def test_world_tilt_factor_is_the_tilt_only(keyframe_run):
    """Its error is the sine of the angle between A·(SLAM up) and the nav up: zero for any heading (and for a
    z-down SLAM world under its flip), the tilt's angle otherwise (against scipy's rotations)."""
    from scipy.spatial.transform import Rotation
    prob = Problem(keyframe_run, SmootherParams(covariance=False))
    gb = GraphBuilder(prob)
    assert gb.world_aligned
    sigma = prob.p.slam_world_tilt_sigma_rad
    assert sigma == pytest.approx(np.radians(0.03))
    flip = Rotation.from_rotvec([np.pi, 0, 0])
    for psi in (-2.5, 0.3, 1.7):
        for base in (Rotation.identity(), flip):
            level = Rotation.from_rotvec([0, 0, psi]) * base
            f = gb.world_tilt_prior(akey(0), level.as_matrix(), 0.0)
            for tilt in (0.0, 0.01, 0.2):
                A = Rotation.from_rotvec([tilt * 0.6, -tilt * 0.8, 0]) * level
                v = gtsam.Values()
                v.insert(akey(0), gtsam.Rot3(A.as_matrix()))
                err = np.linalg.norm(f.unwhitenedError(v))
                assert err == pytest.approx(np.sin(tilt), abs=1e-9), (psi, tilt)  # (Unit3: the sine)
    # not for a world the data tilt from level by more than the hand-eye's warning (the source's word
    # contradicted), a free world, nor with the σ 0 (off)
    assert gb.world_tilt_prior(akey(0), np.eye(3), np.radians(6.0)) is None
    free = replace(keyframe_run, meta={**keyframe_run.meta, "slam_gravity": "free"})
    assert GraphBuilder(Problem(free, SmootherParams(covariance=False))).world_tilt_prior(akey(0), np.eye(3), 0.0) is None
    off = Problem(keyframe_run, SmootherParams(covariance=False, slam_world_tilt_sigma_rad=0.0))
    assert GraphBuilder(off).world_tilt_prior(akey(0), np.eye(3), 0.0) is None
    windowed = Problem(keyframe_run, SmootherParams(covariance=False), lookahead_s=1.0).p
    assert windowed.slam_world_tilt_sigma_rad == pytest.approx(np.radians(0.03))
    assert windowed.slam_known_mount_sigma_rad == 0.0  # (the windowed modes' C stays loose)
