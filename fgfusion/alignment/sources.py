"""What a SLAM source is (shared by the fusion methods and the graph): where its camera-to-IMU
rotation comes from and whether its clock needs an offset."""

from __future__ import annotations

import numpy as np

from ..types import Sequence

__all__ = ["CAMERA_TO_IMU", "GRAVITY", "resolve_camera_to_imu", "resolve_time_offset", "resolve_gravity",
           "known_q_imu_cam"]

CAMERA_TO_IMU = ("auto", "estimate", "known", "identity")
GRAVITY = ("auto", "aligned", "free")


def known_q_imu_cam(sequence: Sequence) -> np.ndarray:
    """The calibration's camera-to-IMU rotation (``camera.q_imu_cam_wxyz`` or ``meta``)."""
    if sequence.camera is not None and sequence.camera.q_imu_cam_wxyz is not None:
        return np.asarray(sequence.camera.q_imu_cam_wxyz, dtype=float)
    for src in (sequence.meta, sequence.meta.get("sim", {})):
        if "q_imu_cam_wxyz" in src:
            return np.asarray(src["q_imu_cam_wxyz"], dtype=float)
    raise ValueError(f"{sequence.name}: camera_to_imu='known' but the sequence provides no "
                     "camera.q_imu_cam_wxyz nor meta['q_imu_cam_wxyz']")


def resolve_camera_to_imu(sequence: Sequence, camera_to_imu: str):
    """Where the SLAM's camera-to-IMU rotation comes from: ``(q_imu_cam or None, how, fallback)``.

    ``"identity"``: the SLAM's poses are of the IMU body (what VIO systems write); ``"known"``:
    the dataset's calibration (EuRoC ``cam0/sensor.yaml`` T_BS, a Kalibr camchain — the
    sequence's ``camera.q_imu_cam_wxyz`` or ``meta["q_imu_cam_wxyz"]``); ``"estimate"``: hand-eye
    on rotations, falling back to the calibration (or identity) when the motion leaves it
    undetermined; ``"auto"``: by what the SLAM source says (``meta["slam_pose"]``: "body" →
    identity, "camera" → the calibration when there is one), else estimate. ``fallback`` is
    ``(q, "fallback-known" | "fallback-identity")`` for an estimate, else None."""
    if camera_to_imu not in CAMERA_TO_IMU:
        raise ValueError(f"camera_to_imu must be one of {', '.join(CAMERA_TO_IMU)}; got {camera_to_imu!r}")
    pose = sequence.meta.get("slam_pose", "unknown")
    try:
        known = known_q_imu_cam(sequence)
    except ValueError:
        known = None
    if camera_to_imu == "auto":
        if pose == "body":
            camera_to_imu = "identity"
        elif pose == "camera" and known is not None:
            camera_to_imu = "known"
        else:
            camera_to_imu = "estimate"
    if camera_to_imu == "identity":
        return np.array([1.0, 0.0, 0.0, 0.0]), "identity", None
    if camera_to_imu == "known":
        return known_q_imu_cam(sequence), "known", None
    if known is not None and pose != "body":
        return None, "estimated", (known, "fallback-known")
    return None, "estimated", (np.array([1.0, 0.0, 0.0, 0.0]), "fallback-identity")


def resolve_time_offset(sequence: Sequence, time_offset):
    """``"auto"`` estimates the SLAM-to-IMU clock offset on recordings and takes 0 on the simulator
    (whose SLAM shares the IMU's clock by construction); ``"estimate"`` always estimates; a number
    is the offset in seconds; ``"none"`` is 0."""
    if time_offset == "auto":
        return "none" if "sim" in sequence.meta else "auto"
    if time_offset == "estimate":
        return "auto"
    if time_offset in ("none", None):
        return "none"
    try:
        return float(time_offset)
    except (TypeError, ValueError):
        raise ValueError(f"time_offset must be 'auto', 'estimate', 'none' or seconds; got {time_offset!r}") from None


def resolve_gravity(sequence: Sequence, gravity: str = "auto") -> str:
    """Is the SLAM's world gravity-aligned (``"aligned"``: only its heading is fitted) or not
    (``"free"``: a three-axis fit)? Decided by what the source is, never by how level its first
    frame happens to be (a monocular SLAM near level would keep its real tilt as a permanent
    roll/pitch bias): ``gravity`` "aligned"/"free" (the user's word), else
    ``meta["slam_gravity"]`` (the loader's or the user's word), else by the poses: IMU-body poses
    (``meta["slam_pose"] == "body"``) are a VI-SLAM's / VIO's, whose world is gravity-aligned;
    camera poses or an unknown source are a visual SLAM's, whose world is its first camera frame."""
    if gravity not in GRAVITY:
        raise ValueError(f"gravity must be one of {', '.join(GRAVITY)}; got {gravity!r}")
    if gravity != "auto":
        return gravity
    said = sequence.meta.get("slam_gravity")
    if said is not None:
        if said not in ("aligned", "free"):
            raise ValueError(f"{sequence.name}: meta['slam_gravity'] must be 'aligned' or 'free'; got {said!r}")
        return said
    return "aligned" if sequence.meta.get("slam_pose") == "body" else "free"
