"""Alignment of a SLAM stream to the IMU and the navigation frame, one module per step (the way
evo keeps ``sync`` apart from ``align``):

* :mod:`.association` — which samples pair up, the gyro's dead reckoning, pair residuals;
* :mod:`.clock` — the SLAM-to-IMU clock offset;
* :mod:`.failures` — re-initialisations and bad poses seen by the gyro;
* :mod:`.rotation_fit` — the rotation fits: hand-eye (camera → IMU) and world → nav;
* :mod:`.sources` — what a SLAM source is (camera or body poses, its clock);
* :mod:`.result` — the immutable per-step results, :class:`Alignment`, :func:`apply_alignment`;
* :mod:`.pipeline` — :func:`align` and :func:`fit_world`, the steps in order.
"""

from .association import (
    TrackInterpolator,
    consecutive_pairs,
    gyro_track,
    pair_residuals,
    relative_rotation_pairs,
)
from .clock import estimate_time_offset
from .failures import detect_slam_failures
from .pipeline import align, align_causal, fit_world, preparation_time
from .result import (
    CAMERA_TO_IMU_LABELS,
    WARN_RESIDUAL_DEG,
    WORLD_TO_NAV,
    Alignment,
    ClockOffset,
    Failures,
    HandEye,
    WorldFit,
    apply_alignment,
)
from .rotation_fit import (
    auto_window,
    conditioning,
    estimate_camera_to_imu,
    estimate_world_to_nav,
    fit_rotation,
    robust_hand_eye,
    undetermined_axis,
    warn_world_residual,
    world_tilt,
)
from .sources import (
    CAMERA_TO_IMU,
    GRAVITY,
    known_q_imu_cam,
    resolve_camera_to_imu,
    resolve_gravity,
    resolve_time_offset,
)

__all__ = ["fit_rotation", "relative_rotation_pairs", "estimate_camera_to_imu",
           "estimate_world_to_nav", "estimate_time_offset", "detect_slam_failures", "world_tilt",
           "Alignment", "align", "align_causal", "preparation_time", "fit_world", "apply_alignment", "auto_window", "gyro_track",
           "resolve_camera_to_imu", "resolve_time_offset", "resolve_gravity", "GRAVITY", "known_q_imu_cam", "CAMERA_TO_IMU",
           "HandEye", "ClockOffset", "Failures", "WorldFit", "WARN_RESIDUAL_DEG", "WORLD_TO_NAV",
           "CAMERA_TO_IMU_LABELS", "TrackInterpolator", "pair_residuals", "consecutive_pairs",
           "conditioning", "robust_hand_eye", "undetermined_axis", "warn_world_residual"]
