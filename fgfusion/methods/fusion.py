"""Bench methods of the thesis's fusion models (``slam``, ``fuse-*``): SI sequences in, tracks out.

Pipeline per call (docs/thesis-reproduction.md explains each choice):

1. the AHRS EKF on the sequence (``ahrs-ekf``'s inputs and parameters, thesis units);
2. the SLAM stream (``sequence.slam`` or ``slam=`` a trajectory file / track) aligned to the
   navigation frame (:mod:`fgfusion.alignment`): ``q_nav_slam`` and — unless
   ``camera_to_imu="known"`` — ``q_imu_cam`` fitted over an initial window against the AHRS
   estimate; ``align=False`` skips the world alignment (the SLAM's world taken as the navigation
   frame, the thesis's set-up and its stated failure; the camera mount is still handled);
3. the SLAM's Euler angles as a measurement, with two noise models: ``R_meas`` (the
   measurement-fusion models) from the SLAM's statistics at rest (T5.1 style), ``R_track`` (the
   track-to-track models) from the SLAM's reported covariance through the Euler-angle Jacobian;
4. synchronisation onto the IMU time line: ``sync="hold"`` (the thesis's zero-order hold) or
   ``"own-time"``; a SLAM sample older than ``lost_after_s`` counts as tracking lost;
5. :func:`kalman_baseline.fusion.run_fusion`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import rotations as rot
from .. import sequence_setup
from ..alignment import Alignment, align, apply_alignment, gyro_track
from ..types import OrientationTrack, Sequence

log = logging.getLogger(__name__)

__all__ = ["run_slam", "run_fuse_augmented", "run_fuse_mmse", "run_fuse_t2t", "run_fuse_t2t_exact",
           "run_fuse_convex", "run_fuse_mtf", "prepare", "FusionInputs"]

DEG = np.pi / 180.0
# T5.1: the thesis's SLAM angle σ at rest (°), for slam_noise="thesis"
THESIS_SLAM_SIGMA_DEG = (0.1788, 0.1247, 0.0427)


# ------------------------------------------------------------------------------------------------
# the AHRS side (thesis units)

def _ahrs_inputs(sequence: Sequence, acc_offset: str = "auto", r_sigma_deg=None) -> dict:
    """gyro °/s, dt, inclinometer+compass angles and the EKF parameters exactly as ``ahrs-ekf``
    builds them (its adapter's :func:`~fgfusion.methods.baseline.thesis_inputs`), so that the
    fusion's AHRS filter is the same filter (checked in ``tests/test_fusion_methods.py``)."""
    from .baseline import thesis_inputs
    return thesis_inputs(sequence, acc_offset=acc_offset, r_sigma_deg=r_sigma_deg)


# ------------------------------------------------------------------------------------------------
# the SLAM side

class FusionInputs:
    """Everything the fusion loop needs, plus what was estimated on the way (for reports)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _slam_track(sequence: Sequence, slam) -> OrientationTrack:
    if slam is None:
        if sequence.slam is None:
            raise ValueError(f"{sequence.name}: no SLAM stream (sequence.slam is None); pass slam=FILE")
        return sequence.slam
    if isinstance(slam, OrientationTrack):
        return slam
    from ..io.trajectory import read_trajectory
    return read_trajectory(Path(slam), frame="slam")


def _known_q_imu_cam(sequence: Sequence) -> np.ndarray:
    if sequence.camera is not None and sequence.camera.q_imu_cam_wxyz is not None:
        return np.asarray(sequence.camera.q_imu_cam_wxyz, dtype=float)
    for src in (sequence.meta, sequence.meta.get("sim", {})):
        if "q_imu_cam_wxyz" in src:
            return np.asarray(src["q_imu_cam_wxyz"], dtype=float)
    raise ValueError(f"{sequence.name}: camera_to_imu='known' but the sequence provides no "
                     "camera.q_imu_cam_wxyz nor meta['q_imu_cam_wxyz']")


def _euler_track(q: np.ndarray) -> np.ndarray:
    from kalman_baseline import quaternion as qm
    return qm.euler(np.asarray(q, dtype=float).reshape(-1, 4))


def _rest_euler_cov(t_slam, z, t0, rest_s) -> np.ndarray | None:
    m = (t_slam >= t0) & (t_slam < t0 + rest_s)
    if m.sum() < 10:
        return None
    d = z[m].copy()
    c = np.arctan2(np.mean(np.sin(d[:, 2])), np.mean(np.cos(d[:, 2])))
    d[:, 2] = rot.wrap_angle(d[:, 2] - c)
    return np.diag(d.var(axis=0))


def _jitter_euler_cov(z: np.ndarray) -> np.ndarray:
    """No rest: the white jitter's variance from second differences, robustly
    (``var(Δ²z) = 6σ²`` for white noise; the MAD ignores the motion's larger curvature)."""
    dd = rot.wrap_angle(np.diff(np.unwrap(z, axis=0), n=2, axis=0))
    s = 1.4826 * np.median(np.abs(dd - np.median(dd, axis=0)), axis=0) / np.sqrt(6.0)
    return np.diag(np.maximum(s, 1e-6) ** 2)


def prepare(sequence: Sequence, *, align_world: bool = True, align_window_s: float | None = None,
            camera_to_imu: str = "estimate", sync: str = "hold", lost_after_s: float = 0.5,
            slam=None, slam_noise_meas: str = "rest", slam_noise_track: str = "reported",
            acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> FusionInputs:
    """Inputs of :func:`kalman_baseline.fusion.run_fusion` for a sequence (module doc)."""
    from kalman_baseline import ahrs_ekf
    from kalman_baseline import fusion as kf

    a = _ahrs_inputs(sequence, acc_offset, ahrs_r_sigma_deg)
    ahrs = ahrs_ekf.run(a["gyr_deg_s"], a["dt"], a["z"], a["params"])
    t = sequence.imu.t
    ref = OrientationTrack(t, ahrs["quat"], ahrs["rot_cov"], sequence.nav_frame, name="ahrs-ekf")

    track = _slam_track(sequence, slam)
    if camera_to_imu == "known":
        q_ic = _known_q_imu_cam(sequence)
    elif camera_to_imu == "estimate":
        q_ic = None
    else:
        raise ValueError(f"camera_to_imu must be 'estimate' or 'known', got {camera_to_imu!r}")
    if align_world or q_ic is None:
        # the hand-eye's relative rotations from the bias-corrected gyro (rest mean, else the
        # AHRS's final bias estimate), the world fit against the AHRS estimate
        cal = a.get("calibration")
        bias = np.asarray(cal["gyro_bias_rad_s"]) if cal else np.radians(ahrs["bias_deg_s"][-1])
        rel = gyro_track(t, sequence.imu.gyr, bias, sequence.nav_frame)
        al = align(ref, track, window_s=align_window_s, q_imu_cam_wxyz=q_ic, relative_ref=rel)
    if not align_world:
        # the thesis's set-up: the SLAM's world frame taken as the navigation frame
        al = Alignment(np.array([1.0, 0.0, 0.0, 0.0]), al.q_imu_cam_wxyz if q_ic is None else q_ic,
                       camera_to_imu="estimated" if q_ic is None else "known", world_to_nav="identity")
    nav = apply_alignment(track, al, sequence.nav_frame)

    z2 = _euler_track(nav.quat_wxyz)
    m = len(nav)
    # R_track: the reported covariance through the Euler Jacobian (first order)
    if slam_noise_track == "reported" and nav.cov is not None:
        R_track = kf.euler_cov_from_rotation_cov(nav.cov, z2[:, 0], z2[:, 1]) if m else np.zeros((0, 3, 3))
    else:
        if slam_noise_track == "reported":
            log.info("%s: the SLAM reports no covariance; the track-to-track models use its rest "
                     "statistics instead", sequence.name)
        R_track = None
    # R_meas: statistics at rest (T5.1), or second-difference jitter when there is no rest
    R_rest = _rest_euler_cov(nav.t, z2, t[0], a.get("rest_s", sequence_setup.rest_window_s(sequence)))
    how = "rest"
    if R_rest is None:
        R_rest = _jitter_euler_cov(z2)
        how = "jitter (no rest window)"
    R_thesis = np.diag((np.array(THESIS_SLAM_SIGMA_DEG) * DEG) ** 2)

    def pick(choice):
        if choice == "rest":
            return np.broadcast_to(R_rest, (m, 3, 3)).copy()
        if choice == "thesis":
            return np.broadcast_to(R_thesis, (m, 3, 3)).copy()
        if choice == "reported":
            return R_track if R_track is not None else np.broadcast_to(R_rest, (m, 3, 3)).copy()
        raise ValueError(f"slam noise must be 'rest', 'thesis' or 'reported', got {choice!r}")

    R_meas_all = pick(slam_noise_meas)
    R_track_all = pick(slam_noise_track)

    if sync == "hold":
        sched = kf.hold_schedule(t, nav.t, nav.valid, lost_after_s)
    elif sync == "own-time":
        sched = kf.own_time_schedule(t, nav.t, nav.valid, lost_after_s)
    else:
        raise ValueError(f"sync must be 'hold' or 'own-time', got {sync!r}")
    meas = kf.SlamMeasurements(z2, R_meas_all, R_track_all)
    return FusionInputs(ahrs_inputs=a, ahrs=ahrs, alignment=al, slam_nav=nav, slam=meas,
                        schedule=sched, R_rest=R_rest, R_rest_source=how)


# ------------------------------------------------------------------------------------------------
# the methods

def _track(sequence: Sequence, out: dict, name: str, inp: FusionInputs) -> OrientationTrack:
    if out["cov_clipped"].any():
        log.warning("%s on %s: the fused covariance was indefinite at %d of %d steps (clipped)", name,
                    sequence.name, int(out["cov_clipped"].sum()), len(out["cov_clipped"]))
    extras = {"quat_cov_trace": out["quat_cov_trace"], "slam_used": out["slam_used"],
              "cov_clipped": out["cov_clipped"],
              "gyro_bias": np.radians(out["x"][:, :3])}
    tr = OrientationTrack(sequence.imu.t, out["quat"], out["rot_cov"], sequence.nav_frame,
                          extras=extras, name=name)
    tr.alignment = inp.alignment  # for reports (not part of the track contract)
    return tr


def _fuse(model: str, sequence: Sequence, *, align: bool, align_window_s, sync: str,
          slam, camera_to_imu: str, lost_after_s: float, slam_noise: str | None, default_noise: str,
          name: str, acc_offset: str = "auto", rho: float = 0.4, rho_mode: str = "elementwise",
          ahrs_r_sigma_deg=None) -> OrientationTrack:
    from kalman_baseline import fusion as kf
    noise = slam_noise or default_noise
    inp = prepare(sequence, align_world=align, align_window_s=align_window_s, camera_to_imu=camera_to_imu,
                  sync=sync, lost_after_s=lost_after_s, slam=slam, slam_noise_meas=noise,
                  slam_noise_track=noise, acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)
    a = inp.ahrs_inputs
    out = kf.run_fusion(model, a["gyr_deg_s"], a["dt"], a["z"], a["params"], inp.slam,
                        inp.schedule.index, rho=rho, rho_mode=rho_mode)
    return _track(sequence, out, name, inp)


_DOC_PARAMS = """
    Parameters: ``align`` (fit the SLAM-world→nav rotation over an initial window; False = the
    thesis's set-up), ``align_window_s`` (None = the shortest initial window with rotation about
    two axes), ``camera_to_imu`` ("estimate" by hand-eye, or "known" from the sequence),
    ``sync`` ("hold" | "own-time"), ``lost_after_s`` (a held SLAM sample older than this is
    tracking lost), ``rho`` (4.10; ``fuse-t2t`` only), ``slam`` (a trajectory file or track instead of
    ``sequence.slam``), ``slam_noise`` ("rest" | "reported" | "thesis"; default per model),
    ``acc_offset`` (the AHRS's accelerometer-offset handling, as ``ahrs-ekf``'s option),
    ``ahrs_r_sigma_deg`` (override the AHRS's R with these σ's, °, as ``ahrs-ekf``'s ``r_sigma_deg``).
"""


def run_fuse_augmented(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                       sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
                       lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> OrientationTrack:
    """Augmented observation vector (4.3–4.4); SLAM noise from its rest statistics."""
    return _fuse("augmented", sequence, align=align, align_window_s=align_window_s, sync=sync,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="rest", name="fuse-augmented",
                 acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


def run_fuse_mmse(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                  sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
                  lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> OrientationTrack:
    """MMSE measurement fusion (4.5–4.6); SLAM noise from its rest statistics."""
    return _fuse("mmse", sequence, align=align, align_window_s=align_window_s, sync=sync,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="rest", name="fuse-mmse",
                 acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


def run_fuse_t2t(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                 sync: str = "hold", rho: float = 0.4, slam=None, camera_to_imu: str = "estimate",
                 lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", rho_mode: str = "elementwise",
                 ahrs_r_sigma_deg=None) -> OrientationTrack:
    """Track-to-track fusion with P12 = ρ√(P1∘P2) (4.7–4.8, 4.10); the SLAM's reported covariance.
    ``rho_mode``: "elementwise" (4.10 as printed, on every element of the error-state covariances)
    or "diagonal" (its diagonal only)."""
    return _fuse("t2t", sequence, align=align, align_window_s=align_window_s, sync=sync, rho=rho,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="reported", name="fuse-t2t",
                 acc_offset=acc_offset, rho_mode=rho_mode, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


def run_fuse_t2t_exact(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                       sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
                       lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> OrientationTrack:
    """Track-to-track fusion with the recursive cross-covariance (4.7–4.9)."""
    return _fuse("t2t-exact", sequence, align=align, align_window_s=align_window_s, sync=sync,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="reported", name="fuse-t2t-exact",
                 acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


def run_fuse_convex(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                    sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
                    lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> OrientationTrack:
    """Basic convex combination, P12 = 0 (4.11–4.12)."""
    return _fuse("convex", sequence, align=align, align_window_s=align_window_s, sync=sync,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="reported", name="fuse-convex",
                 acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


def run_fuse_mtf(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
                 sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
                 lost_after_s: float = 0.5, slam_noise: str | None = None,
                 acc_offset: str = "auto", ahrs_r_sigma_deg=None) -> OrientationTrack:
    """Modified track-to-track fusion (4.1.2.2): common prediction from the fused estimate, two
    measurement corrections with R^m — the SLAM's from its rest statistics, as the measurement-fusion
    models (its R^m is a measurement noise, and the thesis's MTF figure, 1.27e-5 ≈ the augmented
    model's 1.31e-5, is only reachable with it); ``slam_noise="reported"`` for the other reading."""
    return _fuse("mtf", sequence, align=align, align_window_s=align_window_s, sync=sync,
                 slam=slam, camera_to_imu=camera_to_imu, lost_after_s=lost_after_s,
                 slam_noise=slam_noise, default_noise="rest", name="fuse-mtf",
                 acc_offset=acc_offset, ahrs_r_sigma_deg=ahrs_r_sigma_deg)


for _f in (run_fuse_augmented, run_fuse_mmse, run_fuse_t2t, run_fuse_t2t_exact, run_fuse_convex, run_fuse_mtf):
    _f.__doc__ = (_f.__doc__ or "") + _DOC_PARAMS


def run_slam(sequence: Sequence, *, align: bool = True, align_window_s: float | None = None,
             sync: str = "hold", slam=None, camera_to_imu: str = "estimate",
             lost_after_s: float = 0.5, acc_offset: str = "auto") -> OrientationTrack:
    """The SLAM stream alone, aligned to the navigation frame. ``sync="hold"``: on the IMU time
    line by the zero-order hold (what the fusion models see; a held sample lags the motion by up
    to one SLAM interval); ``valid`` is False before the first sample and while tracking is lost
    (the last pose is held there, as a display would). ``sync="own-time"``: the aligned samples at
    their own time stamps (the scorer interpolates between them). ``cov`` is the reported
    covariance in the body frame (without one, the SLAM's jitter statistics)."""
    from kalman_baseline import fusion as kf
    if sync not in ("hold", "own-time"):
        raise ValueError(f"sync must be 'hold' or 'own-time', got {sync!r}")
    inp = prepare(sequence, align_world=align, align_window_s=align_window_s, camera_to_imu=camera_to_imu,
                  sync="hold", lost_after_s=lost_after_s, slam=slam, acc_offset=acc_offset)
    nav = inp.slam_nav
    if sync == "own-time":
        t = nav.t
        j = np.arange(len(nav))
        valid = nav.valid.copy()
    else:
        t = sequence.imu.t
        j = np.clip(np.searchsorted(nav.t, t, side="right") - 1, 0, len(nav) - 1)
        valid = inp.schedule.index >= 0
    q = nav.quat_wxyz[j]
    if nav.cov is not None:
        cov = nav.cov[j]
    else:
        cov = None
    extras = {}
    if cov is None:
        # no reported covariance: the rest statistics' Euler covariance mapped back to rotation
        cov = np.empty((len(t), 3, 3))
        for k in range(len(t)):
            e = rot.euler_zyx(q[k])
            Jinv = np.linalg.inv(kf.euler_rate_jacobian(e[0], e[1]))
            cov[k] = Jinv @ inp.R_rest @ Jinv.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    extras["slam_used"] = valid
    tr = OrientationTrack(t, q, cov, sequence.nav_frame, valid, extras, "slam")
    tr.alignment = inp.alignment
    return tr
