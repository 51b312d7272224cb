"""The hand-eye initialisation of the SLAM alignment variables: the camera-to-IMU mount C (the
prepared stream's, or estimated causally from what the online solver knows so far) and the
SLAM-world-to-nav rotation A per SLAM re-initialisation segment, from the keyframe estimates
(:func:`initial_alignment`)."""

from __future__ import annotations

import numpy as np

from .. import rotations as rot
from . import factors as fx


def initial_alignment(prob, Xk: np.ndarray, upto_t: float | None = None, segments: dict | None = None,
                      mount_required: bool = False, tilts: dict | None = None):
    """Initial C (camera -> IMU; the prepared stream's: known, identity, the gyro's choice of the
    provisional mount (online, once made) or hand-eye) and A per
    re-initialisation segment (:func:`fgfusion.alignment.estimate_world_to_nav` on
    ``X C Z⁻¹``, gravity-aligned when the SLAM source is: :func:`fgfusion.alignment.resolve_gravity`).
    Returns (A of the first segment, C, ok); every segment's A goes into the caller's ``segments``
    (re-initialisation index -> 3x3), when given, and each segment's free fit's tilt from the
    nav vertical (rad: how far the data put its world from level) into ``tilts``: nothing is
    written into ``prob``. ok is False
    with fewer than 4 samples, and (``mount_required``, online) while an estimated mount is not
    determined by the motion so far: the provisional one is then no starting point (a windowed
    solver cannot re-linearise the factors it marginalised at it)."""
    from ..alignment import (
        estimate_camera_to_imu,
        estimate_world_to_nav,
        resolve_gravity,
        warn_world_residual,
    )
    gravity = resolve_gravity(prob.seq, prob.p.slam_gravity)
    # online: the samples that have arrived and been judged by upto_t (slam_known_t)
    sel = np.ones(len(prob.slam_t), bool) if upto_t is None else prob.slam_known_t <= upto_t
    idx = np.flatnonzero(sel)
    if len(idx) < 4:
        return None, None, False
    q_nb = rot.from_matrix(prob.slam_imu_at(Xk, idx))
    q_sc = prob.slam_q_sc[idx]  # (rot.from_matrix(prob.slam_Z[idx]), computed once per stream)
    q_ic = prob.slam_alignment.q_imu_cam_wxyz
    info = prob.slam_alignment.info
    # online, once the gyro has chosen the provisional mount (the calibration or identity: exact where
    # the poses are of the camera or of the IMU body) the poses join at it, not at a hand-eye on the
    # motion so far (on EuRoC V1_01's camera-rate poses, 6 s in, that was 4° off identity: camera
    # run 4 fg-isam2 1.66° over the SLAM's span, at identity 1.24°; docs/smoother.md)
    chosen = bool(info.get("provisional_mount_checked")) and upto_t is not None and upto_t >= info["provisional_mount_at_s"]
    if prob.slam_alignment.camera_to_imu == "estimated" and upto_t is not None and not chosen:
        # online: the mount from what is known at upto_t (causal), on the solver's keyframe
        # estimates: relative rotations pooled over four lags, 10°–143° of camera rotation
        # (the online modes keep C nearly fixed, so its first value matters)
        try:
            q_ic = estimate_camera_to_imu(q_nb, q_sc, prob.slam_t[idx], lag_s=(0.5, 1.0, 2.0, 4.0),
                                          min_angle_rad=prob.p.handeye_min_rotation_rad, max_angle_rad=2.5,
                                          min_conditioning=0.05, min_pairs=5)["q_imu_cam_wxyz"]
        except ValueError:
            if mount_required:
                return None, None, False
            # not determined by the motion so far: the stream's provisional mount (the graph's C
            # refines it as rotation accumulates)
            q_ic = prob.slam_alignment.q_imu_cam_wxyz
    C = fx.mat(q_ic)
    worlds = {}
    q_gyro = None  # the keyframes' gyro-and-gravity orientations (the tilt pass), when a residual needs them

    def on_the_gyro(m):
        """The orientations without the magnetometer (the causal tilt pass: gyro and gravity; its
        heading drifts with the gyro only) at the samples ``m`` of ``idx``: the residual's other fit
        (the keyframes' heading, the batch's first guess and the online history, is the
        magnetometer's where one is used)."""
        nonlocal q_gyro
        if q_gyro is None:
            q_gyro = rot.from_matrix(prob.slam_imu_at(prob._tilt_pass(), idx))
        return q_gyro[m]
    for r in np.unique(prob.slam_reinit[idx]):
        m = prob.slam_reinit[idx] == r
        wn = estimate_world_to_nav(q_nb[m], q_sc[m], q_ic, gravity=gravity)
        worlds[int(r)] = fx.mat(wn["q_nav_slam_wxyz"])
        if tilts is not None:
            tilts[int(r)] = float(wn["tilt_rad"])
        warn_world_residual(wn["rms_rad"], "the graph's keyframes", (lambda m=m: on_the_gyro(m)) if prob.use_mag else None,
                            q_sc[m], q_ic, gravity=gravity, where=f"{prob.seq.name}, segment {int(r)}")
    if segments is not None:
        segments.update(worlds)
    return worlds[int(prob.slam_reinit[idx][0])], C, True
