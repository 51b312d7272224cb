"""The constant rotations between a SLAM stream and the navigation frame (least-squares fits).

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
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from .. import rotations as rot
from ..rest import TIME_TOL_S, count_upto
from ..types import OrientationTrack
from .association import lag_pairs, relative_rotation_pairs
from .result import WARN_RESIDUAL_DEG, HandEye, WorldFit

log = logging.getLogger(__name__)

__all__ = ["fit_rotation", "estimate_camera_to_imu", "robust_hand_eye", "undetermined_axis",
           "world_tilt", "estimate_world_to_nav", "warn_world_residual", "auto_window", "growing_window", "hand_eye_conditioning", "PrefixConditioning",
           "conditioning", "GRAVITY_MODES"]

GRAVITY_MODES = ("free", "aligned")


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


def conditioning(vb: np.ndarray) -> float:
    """Second singular value / first of the relative-rotation vectors: 0 when all rotations are
    about one axis (the hand-eye rotation is then undetermined about it), 1 for two equal axes."""
    if len(vb) < 2:
        return 0.0
    s = np.linalg.svd(vb, compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


_conditioning = conditioning  # (auto_window's keyword of the same name shadows it)


def estimate_camera_to_imu(q_nb: np.ndarray, q_slam_cam: np.ndarray, t: np.ndarray, *,
                           lag_s: float | tuple = 0.5, min_angle_rad: float = np.radians(2.0),
                           max_angle_rad: float | None = None, min_conditioning: float = 1e-3,
                           min_pairs: int = 2) -> HandEye:
    """Hand-eye calibration on rotations: ``q_imu_cam`` from synchronised body (``q_nb``) and
    camera (``q_slam_cam``) orientations at times ``t``. ``lag_s``: one lag or several whose
    pairs are pooled; pairs whose camera rotation is outside ``[min_angle_rad, max_angle_rad]``
    are left out (noise-dominated / near π, where the rotation vector is ill-defined). Fails
    (ValueError) below ``min_pairs`` pairs or ``min_conditioning``."""
    lags = tuple(lag_s) if isinstance(lag_s, (tuple, list)) else (float(lag_s),)
    va, vb = [], []
    for lag in lags:
        a, b = relative_rotation_pairs(q_nb, q_slam_cam, t, lag, min_angle_rad)
        if max_angle_rad is not None:
            keep = np.linalg.norm(b, axis=1) < max_angle_rad
            a, b = a[keep], b[keep]
        va.append(a)
        vb.append(b)
    va, vb = np.concatenate(va), np.concatenate(vb)
    cond = conditioning(vb)
    if len(va) < max(2, min_pairs) or cond < min_conditioning:
        raise ValueError(
            f"camera-to-IMU rotation: the alignment window has {len(va)} usable relative rotations "
            f"(>{np.degrees(min_angle_rad):.1f}° over {', '.join(f'{x:g}' for x in lags)} s) with conditioning "
            f"{cond:.2g}; it needs rotation about at least two axes — lengthen the window or pass "
            "camera_to_imu='known'")
    if cond < 0.05:
        log.warning("camera-to-IMU rotation: poorly conditioned (%.3f): the window's motion is "
                    "almost about one axis", cond)
    q, rms = fit_rotation(va, vb)
    return HandEye(q, rms, len(va), cond)


def robust_hand_eye(q_rel: np.ndarray, q_sc: np.ndarray, ts: np.ndarray, lag_s: float,
                    min_angle_rad: float) -> HandEye:
    """:func:`estimate_camera_to_imu`, refitted once without the pairs more than 3× the median
    residual away (a re-initialisation or a bad pose spoils the pairs across it)."""
    he = estimate_camera_to_imu(q_rel, q_sc, ts, lag_s=lag_s, min_angle_rad=min_angle_rad)
    va, vb = relative_rotation_pairs(q_rel, q_sc, ts, lag_s, min_angle_rad)
    r = np.linalg.norm(va - rot.rotate(np.broadcast_to(he.q_imu_cam_wxyz, (len(vb), 4)), vb), axis=1)
    keep = r <= 3 * max(np.median(r), 1e-4)
    if keep.sum() >= 5 and (~keep).any():
        q, rms = fit_rotation(va[keep], vb[keep])
        he = HandEye(q, rms, int(keep.sum()), he.conditioning, int((~keep).sum()))
    return he


def undetermined_axis(q_sc: np.ndarray, ts: np.ndarray, lag_s: float, min_angle_rad: float) -> np.ndarray:
    """The camera axis the window's rotations are (nearly) all about (NaN when there are none)."""
    _, vb = relative_rotation_pairs(q_sc, q_sc, ts, lag_s, min_angle_rad)
    if len(vb) == 0:
        return np.array([np.nan] * 3)
    return np.linalg.svd(vb, full_matrices=False)[2][0]


def world_tilt(q_nav_slam: np.ndarray) -> tuple[float, int]:
    """How far the SLAM world's z axis is from the navigation frame's vertical under
    ``q_nav_slam``: ``(angle_rad, sign)`` with ``sign`` +1 when it maps to +z, −1 to −z (a z-up
    SLAM world in a z-down NED frame)."""
    z = rot.to_matrix(np.asarray(q_nav_slam, dtype=float))[:, 2]
    sign = 1 if z[2] >= 0 else -1
    return float(rot.angle_between_vectors(z, [0.0, 0.0, float(sign)])), sign


def _level(q_nav_slam: np.ndarray) -> np.ndarray:
    """The rotation nearest ``q_nav_slam`` that maps the SLAM world's z exactly onto ±z of the
    navigation frame (the smallest tilt correction, applied on the navigation side)."""
    z = rot.to_matrix(q_nav_slam)[:, 2]
    target = np.array([0.0, 0.0, 1.0 if z[2] >= 0 else -1.0])
    axis = np.cross(z, target)
    s, c = np.linalg.norm(axis), float(z @ target)
    if s < 1e-12:
        return rot.normalize(np.asarray(q_nav_slam, dtype=float))
    return rot.normalize(rot.mul(rot.exp(axis / s * np.arctan2(s, c)), q_nav_slam))


def estimate_world_to_nav(q_nb: np.ndarray, q_slam_cam: np.ndarray, q_imu_cam: np.ndarray, *,
                          gravity: str = "free", tilt_tol_rad: float = np.radians(WARN_RESIDUAL_DEG),
                          heading_mask: np.ndarray | None = None) -> WorldFit:
    """``q_nav_slam`` from synchronised samples of ``q_nb ⊗ q_imu_cam ⊗ q_slam_cam⁻¹``.

    ``gravity="free"``: their least-squares (Markley) average — every axis from the reference,
    so the fit inherits the reference's (an AHRS's) tilt errors. ``"aligned"``: the SLAM world is
    gravity-aligned (a VI-SLAM's is), so ``q_nav_slam`` is a heading (plus a z flip for z-up vs
    z-down): only the heading is fitted (:func:`fgfusion.rotations.best_z_rotation`), the
    vertical is the SLAM's own; a free fit tilted more than ``tilt_tol_rad`` is warned about.
    Which one a source needs is :func:`fgfusion.alignment.sources.resolve_gravity`'s decision
    (what the source is), not this fit's. ``heading_mask``: the samples the heading is fitted on
    (e.g. only the start, where a reference without a magnetometer has not drifted yet); default
    all."""
    if gravity not in GRAVITY_MODES:
        raise ValueError(f"gravity: expected 'free' or 'aligned' (a sequence's 'auto' is resolved by "
                         f"fgfusion.alignment.resolve_gravity), got {gravity!r}")
    samples = rot.mul(rot.mul(q_nb, q_imu_cam), rot.conj(q_slam_cam))
    hm = np.ones(len(samples), bool) if heading_mask is None else np.asarray(heading_mask, bool)
    if hm.sum() < 1:
        hm = np.ones(len(samples), bool)
    q = rot.average(samples[hm])
    tilt, _ = world_tilt(q)
    if gravity == "aligned":
        if tilt > tilt_tol_rad:
            log.warning("world alignment: the SLAM world is said to be gravity-aligned, but the free fit "
                        "tilts it %.1f° from the vertical (check the frame: z up/down, body vs camera)",
                        np.degrees(tilt))
        level = _level(q)
        psi = rot.best_z_rotation(np.broadcast_to(level, samples[hm].shape), samples[hm])
        q = rot.normalize(rot.mul(rot.z_rotation(psi), level))
    ang = rot.angle_between(samples[hm], q[None])  # over the samples the fit used
    return WorldFit(q, float(np.sqrt(np.mean(ang**2))), len(samples), tilt, gravity)


def warn_world_residual(rms_rad: float, reference: str, q_nb_gyro, q_slam_cam: np.ndarray,
                        q_imu_cam: np.ndarray, *, gravity: str = "free", heading_mask: np.ndarray | None = None,
                        where: str = "", warn_deg: float = WARN_RESIDUAL_DEG) -> str | None:
    """The one judgement of a world fit's residual (the fusion models' :func:`fit_world`, the
    graph's hand-eye initialisation): above ``warn_deg`` ``reference``·C·Z⁻¹ is not one rotation —
    either the SLAM stream is misread (quaternion order, camera vs body poses, its frame), or the
    reference's heading is not the gyro's (a magnetometer with uncalibrated hard/soft iron, or in a
    disturbance, bends it as the body turns). The same fit on the gyro's rotations at the same
    samples (``q_nb_gyro``: an array, a callable giving it — called only when the residual is
    large — or None: none known) tells the two apart. ``reference``: what the fit ran on, as the
    message names it; ``where``: the sequence's name, the segment. Logs the warning and returns
    its text (None: no warning)."""
    res_deg = float(np.degrees(rms_rad))
    if not res_deg > warn_deg:
        return None
    if callable(q_nb_gyro):
        q_nb_gyro = q_nb_gyro()
    gyro_deg = None
    if q_nb_gyro is not None:
        fit = estimate_world_to_nav(q_nb_gyro, q_slam_cam, q_imu_cam, gravity=gravity, heading_mask=heading_mask)
        gyro_deg = float(np.degrees(fit.rms_rad))
    head = f"{where + ': ' if where else ''}SLAM alignment residual {res_deg:.1f}° (> {warn_deg:.0f}°) against {reference}"
    if gyro_deg is not None and gyro_deg <= warn_deg:
        msg = (f"{head} but {gyro_deg:.1f}° against the gyro's rotations: the magnetometer disagrees with the gyro "
               f"and the SLAM (uncalibrated hard/soft iron or a disturbance bends the heading of {reference}); the SLAM "
               "stream agrees with the IMU")
    else:
        gyro = "" if gyro_deg is None else f", {gyro_deg:.1f}° against the gyro's rotations alone"
        msg = (f"{head}{gyro}: check the quaternion order (wxyz vs xyzw), whether the poses are of the camera "
               "or the IMU body, and the SLAM's frame")
    log.warning("%s", msg)
    return msg


def growing_window(t0: float, t_end: float, accept, *, min_s: float = 10.0, step_s: float = 2.0) -> float | None:
    """The shortest initial window ``w`` = ``min_s``, ``min_s + step_s``, ... (with ``t0 + w ≤
    t_end`` up to :data:`fgfusion.rest.TIME_TOL_S`) that ``accept(w)`` takes; None when none does.
    The one growing-window search: the hand-eye fit's window (:func:`auto_window`) and the online
    preparation's start (:func:`fgfusion.alignment.pipeline.preparation_time`)."""
    w = min_s
    while t0 + w <= t_end + TIME_TOL_S:  # (the window ending on t_end, whatever the clock's start)
        if accept(w):
            return float(w)
        w += step_s
    return None


def hand_eye_conditioning(q_wxyz: np.ndarray, t: np.ndarray, lag_s: float = 0.5,
                          min_angle_rad: float = np.radians(2.0)) -> float:
    """:func:`conditioning` of a stream's relative rotations (pairs ``lag_s`` apart turning more
    than ``min_angle_rad``): ≥ 0.2 when it turned about two axes, enough for a hand-eye fit."""
    _, vb = relative_rotation_pairs(q_wxyz, q_wxyz, t, lag_s, min_angle_rad)
    return _conditioning(vb)


class PrefixConditioning:
    """:func:`hand_eye_conditioning` of every prefix (the first ``n`` samples) of one stream, from
    its relative-rotation pairs computed once: a growing window (:func:`auto_window`,
    :func:`~fgfusion.alignment.pipeline.preparation_time`) asks it of ever longer prefixes. The
    same numbers as ``hand_eye_conditioning(q[:n], t[:n], ...)``: a prefix's pairs are the
    stream's whose later sample lies within it (:func:`~.association.lag_pairs`)."""

    def __init__(self, q_wxyz: np.ndarray, t: np.ndarray, lag_s: float = 0.5,
                 min_angle_rad: float = np.radians(2.0)):
        i, j = lag_pairs(t, lag_s)
        vb = rot.log(rot.mul(rot.conj(q_wxyz[i]), q_wxyz[j]))
        big = np.linalg.norm(vb, axis=1) >= min_angle_rad
        self._vb, self._j = vb[big], j[big]

    def __call__(self, n: int) -> float:
        return _conditioning(self._vb[self._j < n])


def auto_window(ref: OrientationTrack, slam: OrientationTrack, *, min_s: float = 10.0,
                step_s: float = 2.0, conditioning: float = 0.2, lag_s: float = 0.5,
                min_angle_rad: float = np.radians(2.0)) -> float:
    """The shortest initial window (≥ ``min_s``, from the SLAM's first sample) whose camera
    motion makes the hand-eye problem well conditioned (:func:`hand_eye_conditioning` ≥
    ``conditioning``, i.e. rotation about two axes); the whole overlap when none is."""
    t0 = max(ref.t[0], slam.t[0])
    t_end = min(ref.t[-1], slam.t[-1])
    sel = (slam.t >= t0) & slam.valid
    ts = slam.t[sel]
    cond = PrefixConditioning(slam.quat_wxyz[sel], ts, lag_s, min_angle_rad)

    def accept(w):
        n = count_upto(ts, t0 + w)  # the window's samples: a prefix
        return n > 2 and cond(n) >= conditioning
    w = growing_window(t0, t_end, accept, min_s=min_s, step_s=step_s)
    return float(t_end - t0) if w is None else w
