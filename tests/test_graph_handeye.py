"""The hand-eye initialisation's residual warning (fgfusion/graph/handeye.py) says what is wrong:
the magnetometer's heading (uncalibrated iron bends the keyframes' heading the world fit runs
on) or the SLAM stream itself (misread quaternions)."""

from __future__ import annotations

import logging

import numpy as np

from fgfusion import rotations as rot
from fgfusion.graph import SmootherParams
from fgfusion.graph.problem import Problem
from fgfusion.sim.thesis import simulate_thesis

HANDEYE = "fgfusion.graph.handeye"


def _warnings(caplog, seq):
    prob = Problem(seq, SmootherParams(covariance=False))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=HANDEYE):
        A, C, ok = prob.handeye(prob.initial_guess())
    assert ok
    return [r.getMessage() for r in caplog.records if r.name == HANDEYE], A, C


def test_an_uncalibrated_hard_iron_is_named_not_the_slam_stream(caplog):
    # 30 uT of hard iron in a 41 uT field: the first guess's heading (magnetometer-aided) is bent
    # as the body turns, so the world fit on it has a large residual, while the SLAM agrees with
    # the gyro; the message said "check the quaternion order, body vs camera poses" (misleading)
    seq = simulate_thesis(0, rest_s=4.0, segment_s=4.0, mag_hard_iron_uT=(30.0, 0.0, 0.0))
    msgs, _, C = _warnings(caplog, seq)
    assert len(msgs) == 1 and "magnetometer disagrees" in msgs[0] and "quaternion order" not in msgs[0], msgs
    # the hand-eye's mount needs relative rotations only: right with the bent heading too
    assert np.degrees(rot.angle_between(rot.from_matrix(C), seq.meta["sim"]["q_imu_cam_wxyz"])) < 1.0
    # without the iron: no warning
    assert _warnings(caplog, simulate_thesis(0, rest_s=4.0, segment_s=4.0))[0] == []


def test_a_slam_stream_that_disagrees_with_the_gyro_is_still_named(caplog):
    # the prepared SLAM rotations turned about the SLAM world's z by 20°/s (a stream no IMU
    # orientation explains, the gyro's neither): the message points at the stream, as before
    seq = simulate_thesis(0, rest_s=4.0, segment_s=4.0)
    prob = Problem(seq, SmootherParams(covariance=False))
    a = np.radians(20.0) * (prob.slam_t - prob.slam_t[0])
    Rz = np.zeros((len(a), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a), 1.0
    prob.slam_Z = Rz @ prob.slam_Z
    with caplog.at_level(logging.WARNING, logger=HANDEYE):
        prob.handeye(prob.initial_guess())
    msgs = [r.getMessage() for r in caplog.records if r.name == HANDEYE]
    assert msgs and all("quaternion order" in m and "on the gyro's heading alone" in m for m in msgs), msgs
