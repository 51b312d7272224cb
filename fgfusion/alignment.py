"""Frame alignment between a SLAM stream and the navigation frame (least-squares rotation fits).

The thesis's stated failure (ch. 5 conclusions) is that the SLAM and the AHRS use different
references: the SLAM's world is its first camera frame, the AHRS's is NED. With

    q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹

(``q_nb`` body→nav from an AHRS, ``q_slam_cam`` camera→SLAM-world from the SLAM), two constant
rotations are unknown:

* ``q_imu_cam`` (camera → IMU body), when the mount is not calibrated: **hand-eye on rotations**.
  For two times i, j the body's and the camera's relative rotations satisfy
  ``A_ij = q_imu_cam ⊗ B_ij ⊗ q_imu_cam⁻¹`` (``A_ij = q_nb,i⁻¹ q_nb,j``,
  ``B_ij = q_sc,i⁻¹ q_sc,j``), so their rotation vectors satisfy ``log A = R_ic log B``: a
  Wahba problem (:func:`fit_rotation`), independent of both world frames. It needs rotation about
  at least two non-parallel axes in the window (reported as ``conditioning``).
* ``q_nav_slam``: with ``q_imu_cam`` known, each pair of samples gives
  ``q_nav_slam ≈ q_nb ⊗ q_imu_cam ⊗ q_slam_cam⁻¹``; the least-squares (chordal) fit over the window
  is Markley's quaternion average (:func:`fgfusion.rotations.average`).

Both fits use an initial window of the sequence (the AHRS estimate there is the reference, so
the alignment inherits the AHRS's absolute error, averaged over the window). The window's data is
used non-causally (the thesis ran everything offline too).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from . import rotations as rot
from .metrics import resample
from .types import OrientationTrack

log = logging.getLogger(__name__)

__all__ = ["fit_rotation", "relative_rotation_pairs", "estimate_camera_to_imu",
           "estimate_world_to_nav", "Alignment", "align", "apply_alignment", "auto_window", "gyro_track"]


def fit_rotation(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Least-squares rotation ``R`` with ``a_i ≈ R b_i`` (Wahba / Kabsch, SVD with the
    determinant fix, via scipy's ``Rotation.align_vectors``). Returns ``(q_wxyz, rms)`` with the
    weighted RMS residual ``|a − R b|``."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.atleast_2d(np.asarray(b, dtype=float))
    if a.shape != b.shape or a.shape[1] != 3:
        raise ValueError(f"fit_rotation: a and b must both be (N, 3); got {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError("fit_rotation: at least two vector pairs are needed")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float)
    r, _ = Rotation.align_vectors(a, b, weights=w)
    res = a - r.apply(b)
    rms = float(np.sqrt(np.sum(w * np.sum(res**2, axis=1)) / np.sum(w)))
    return rot.from_rotation(r), rms


def relative_rotation_pairs(q_a: np.ndarray, q_b: np.ndarray, t: np.ndarray, lag_s: float,
                            min_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors of the relative rotations ``q(t_i)⁻¹ ⊗ q(t_j)`` of two synchronised
    orientation series, for pairs ``j`` = the first sample at least ``lag_s`` after ``i``; pairs
    whose camera (``q_b``) rotation is below ``min_angle_rad`` are dropped (noise-dominated).
    Returns ``(rotvec_a, rotvec_b)``."""
    t = np.asarray(t, dtype=float)
    j = np.searchsorted(t, t + lag_s, side="left")
    ok = j < len(t)
    i = np.flatnonzero(ok)
    j = j[ok]
    va = rot.log(rot.mul(rot.conj(q_a[i]), q_a[j]))
    vb = rot.log(rot.mul(rot.conj(q_b[i]), q_b[j]))
    big = np.linalg.norm(vb, axis=1) >= min_angle_rad
    return va[big], vb[big]


def _conditioning(vb: np.ndarray) -> float:
    """Second singular value / first of the relative-rotation vectors: 0 when all rotations are
    about one axis (the hand-eye rotation is then undetermined about it), 1 for two equal axes."""
    if len(vb) < 2:
        return 0.0
    s = np.linalg.svd(vb, compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def estimate_camera_to_imu(q_nb: np.ndarray, q_slam_cam: np.ndarray, t: np.ndarray, *,
                           lag_s: float = 0.5, min_angle_rad: float = np.radians(2.0)) -> dict:
    """Hand-eye calibration on rotations: ``q_imu_cam`` from synchronised body (``q_nb``) and
    camera (``q_slam_cam``) orientations at times ``t``. Returns a dict with ``q_imu_cam_wxyz``,
    ``rms_rad`` (residual of the rotation-vector fit), ``pairs``, ``conditioning``."""
    va, vb = relative_rotation_pairs(q_nb, q_slam_cam, t, lag_s, min_angle_rad)
    cond = _conditioning(vb)
    if len(va) < 2 or cond < 1e-3:
        raise ValueError(
            f"camera-to-IMU rotation: the alignment window has {len(va)} usable relative rotations "
            f"(>{np.degrees(min_angle_rad):.1f}° over {lag_s} s) with conditioning {cond:.2g}; it needs "
            "rotation about at least two axes — lengthen the window or pass camera_to_imu='known'")
    if cond < 0.05:
        log.warning("camera-to-IMU rotation: poorly conditioned (%.3f): the window's motion is "
                    "almost about one axis", cond)
    q, rms = fit_rotation(va, vb)
    return {"q_imu_cam_wxyz": q, "rms_rad": rms, "pairs": len(va), "conditioning": cond}


def estimate_world_to_nav(q_nb: np.ndarray, q_slam_cam: np.ndarray, q_imu_cam: np.ndarray) -> dict:
    """``q_nav_slam`` = the least-squares (Markley) average of ``q_nb ⊗ q_imu_cam ⊗ q_slam_cam⁻¹``
    over synchronised samples; ``rms_rad`` the RMS angle of the samples from the average."""
    samples = rot.mul(rot.mul(q_nb, q_imu_cam), rot.conj(q_slam_cam))
    q = rot.average(samples)
    ang = rot.angle_between(samples, q[None])
    return {"q_nav_slam_wxyz": q, "rms_rad": float(np.sqrt(np.mean(ang**2))), "samples": len(samples)}


@dataclass
class Alignment:
    """The two constant rotations and how they were obtained."""

    q_nav_slam_wxyz: np.ndarray
    q_imu_cam_wxyz: np.ndarray
    window_s: tuple[float, float] = (float("nan"), float("nan"))
    camera_to_imu: str = "estimated"  # "estimated" | "known" | "identity"
    world_to_nav: str = "estimated"  # "estimated" | "identity" (align=False)
    info: dict = field(default_factory=dict)


def auto_window(ref: OrientationTrack, slam: OrientationTrack, *, min_s: float = 10.0,
                step_s: float = 2.0, conditioning: float = 0.2, lag_s: float = 0.5,
                min_angle_rad: float = np.radians(2.0)) -> float:
    """The shortest initial window (≥ ``min_s``, from the SLAM's first sample) whose camera
    motion makes the hand-eye problem well conditioned (:func:`_conditioning` ≥ ``conditioning``,
    i.e. rotation about two axes); the whole overlap when none is."""
    t0 = max(ref.t[0], slam.t[0])
    t_end = min(ref.t[-1], slam.t[-1])
    q_sc = slam.quat_wxyz
    w = min_s
    while t0 + w < t_end:
        m = (slam.t >= t0) & (slam.t <= t0 + w) & slam.valid
        if m.sum() > 2:
            _, vb = relative_rotation_pairs(q_sc[m], q_sc[m], slam.t[m], lag_s, min_angle_rad)
            if _conditioning(vb) >= conditioning:
                return float(w)
        w += step_s
    return float(t_end - t0)


def gyro_track(t: np.ndarray, gyr_rad_s: np.ndarray, bias_rad_s=None, frame: str = "gyro") -> OrientationTrack:
    """Dead reckoning from identity: ``q_k+1 = q_k ⊗ Exp((ω_k − b) Δt_k)`` (sample k = the mean
    rate over [t_k, t_k+1]). Its absolute orientation is meaningless, its relative rotations over
    a second are accurate to the gyro noise (≈0.06° over 0.5 s at the thesis's σ), far better
    than an AHRS whose estimate follows its noisy inclinometer/compass."""
    t = np.asarray(t, dtype=float)
    w = np.asarray(gyr_rad_s, dtype=float) - (0.0 if bias_rad_s is None else np.asarray(bias_rad_s))
    steps = rot.exp(w[:-1] * np.diff(t)[:, None])
    out = np.empty((len(t), 4))
    out[0] = (1.0, 0.0, 0.0, 0.0)
    # a sequential product, written out on Python floats (rot.mul's formula, the same roundings;
    # rot.mul on single rows costs ~30 µs a step, most of the fusion methods' time)
    pw, px, py, pz = 1.0, 0.0, 0.0, 0.0
    for k, (qw, qx, qy, qz) in enumerate(steps.tolist()):
        pw, px, py, pz = (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                          pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)
        out[k + 1] = (pw, px, py, pz)
    return OrientationTrack(t, rot.normalize(out), frame=frame, name="gyro")


def align(ref: OrientationTrack, slam: OrientationTrack, *, window_s: float | None = None,
          t_start: float | None = None, q_imu_cam_wxyz: np.ndarray | None = None,
          relative_ref: OrientationTrack | None = None,
          lag_s: float = 0.5, min_angle_rad: float = np.radians(2.0)) -> Alignment:
    """Estimate the alignment from an initial window.

    ``ref``: a body→nav orientation estimate (e.g. the AHRS EKF's) covering the window; ``slam``:
    camera→SLAM-world orientations. ``window_s`` (from ``t_start``, default the SLAM's first
    sample; ``None`` = :func:`auto_window`). ``q_imu_cam_wxyz`` known → only ``q_nav_slam`` is
    fitted. ``relative_ref``: a body orientation track used only for the hand-eye's relative
    rotations (e.g. :func:`gyro_track`); default ``ref``."""
    t0 = float(slam.t[0] if t_start is None else t_start)
    if window_s is None:
        window_s = auto_window(ref, slam, lag_s=lag_s, min_angle_rad=min_angle_rad)
    t1 = t0 + float(window_s)
    m = (slam.t >= t0) & (slam.t <= t1) & slam.valid & (slam.t >= ref.t[0]) & (slam.t <= ref.t[-1])
    if m.sum() < 3:
        raise ValueError(f"alignment window [{t0:.3f}, {t1:.3f}] s holds {int(m.sum())} valid SLAM "
                         "samples inside the reference's span; at least 3 are needed")
    ts = slam.t[m]
    q_sc = slam.quat_wxyz[m]
    q_nb, _, _ = resample(ref, ts)
    info: dict = {"window_samples": int(m.sum())}
    if q_imu_cam_wxyz is None:
        q_rel = q_nb if relative_ref is None else resample(relative_ref, ts)[0]
        he = estimate_camera_to_imu(q_rel, q_sc, ts, lag_s=lag_s, min_angle_rad=min_angle_rad)
        q_ic = he["q_imu_cam_wxyz"]
        how = "estimated"
        info.update({f"hand_eye_{k}": v for k, v in he.items() if k != "q_imu_cam_wxyz"})
    else:
        q_ic = rot.normalize(np.asarray(q_imu_cam_wxyz, dtype=float))
        how = "known"
    wn = estimate_world_to_nav(q_nb, q_sc, q_ic)
    info.update({"world_rms_rad": wn["rms_rad"]})
    log.info("alignment over [%.1f, %.1f] s: camera-to-IMU %s, world residual %.3f°", t0, t1, how,
             np.degrees(wn["rms_rad"]))
    return Alignment(wn["q_nav_slam_wxyz"], q_ic, (t0, t1), how, "estimated", info)


def apply_alignment(slam: OrientationTrack, alignment: Alignment, nav_frame: str) -> OrientationTrack:
    """The SLAM stream as a body→nav track: ``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``.

    The SLAM's covariance is a right perturbation of ``q_slam_cam`` (camera frame); with
    ``q_slam_cam ⊗ Exp(δc)``, ``q_nb ⊗ Exp(R_ic δc)`` follows, so ``Σ_body = R_ic Σ_cam R_icᵀ``
    (the alignment rotations themselves are treated as exact)."""
    q_ic = alignment.q_imu_cam_wxyz
    q = rot.mul(rot.mul(alignment.q_nav_slam_wxyz, slam.quat_wxyz), rot.conj(q_ic))
    cov = None
    if slam.cov is not None:
        R = rot.to_matrix(q_ic)
        cov = R @ slam.cov @ R.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    return OrientationTrack(slam.t, rot.normalize(q), cov, nav_frame, slam.valid.copy(),
                            dict(slam.extras), slam.name or "slam")
