"""The thesis's monocular EKF SLAM (:mod:`kalman_baseline.monoslam`) on a sequence's images.

* :func:`monoslam_track` — the raw SLAM output: camera -> SLAM-world orientation (the world is the
  first camera frame) with its 3×3 right-perturbation covariance (rad²) per image, frame
  ``"slam"``: exactly what ``Sequence.slam`` holds, so the fusion models and the smoother can use
  it (:func:`with_monoslam` puts it there).
* :func:`run_monoslam` — the registered method ``monoslam``: the same orientations mapped to the
  IMU body in the navigation frame, ``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``, with
  ``q_imu_cam`` from the camera calibration (or hand-eye estimated) and ``q_nav_slam`` fitted by
  :mod:`fgfusion.alignment` against a reference over an initial window: the thesis's AHRS EKF
  (``align="ahrs"``, default; no truth used) or the truth (``align="truth"``, an oracle for
  judging the SLAM alone). Returned at the IMU stamps inside the camera's span (slerp between
  images, so up to one image interval non-causal; covariance of the previous image).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from .. import rotations as rot
from ..alignment import align as fit_alignment
from ..alignment import apply_alignment
from ..blas import single_thread_blas
from ..metrics import resample
from ..types import OrientationTrack, Sequence

log = logging.getLogger(__name__)

__all__ = ["monoslam_track", "run_monoslam", "with_monoslam", "camera_truth"]


def _params(**kw):
    from kalman_baseline.monoslam import MonoSLAMParams

    names = {f.name for f in dataclasses.fields(MonoSLAMParams)}
    unknown = sorted(set(kw) - names)
    if unknown:
        raise ValueError(f"monoslam: unknown parameter(s) {', '.join(unknown)}; accepted: "
                         f"{', '.join(sorted(names))}")
    return MonoSLAMParams(**kw)


def monoslam_track(sequence: Sequence, *, max_frames: int | None = None, **slam_params) -> OrientationTrack:
    """Run MonoSLAM over ``sequence.camera``; the raw track in frame ``"slam"``.

    ``slam_params``: any field of :class:`kalman_baseline.monoslam.MonoSLAMParams`
    (``sigma_alpha``, ``target_visible``, ``motion_model`` …). ``max_frames`` limits the run.
    Extras per image: ``n_features`` (map size), ``n_visible``, ``n_searched``, ``n_matched``,
    ``n_inliers``, ``n_added``, ``position_slam`` (camera centre, SLAM units), ``seconds``
    (processing time, image loading excluded), and with ``record`` (default on) ``features``:
    per image a dict (object array) of the predicted pixels and 2×2 innovation covariances of
    the features in view, the matches with their RANSAC verdicts, the map points and the camera
    pose — what :func:`fgfusion.viz.rerun_bridge.log_run` draws. ``valid`` is False where fewer than 3 features
    were inliers (the orientation there is a pure prediction).
    """
    from kalman_baseline.monoslam import Camera, MonoSLAM

    cam = sequence.camera
    if cam is None:
        raise ValueError(f"{sequence.name}: monoslam needs a camera stream (sequence.camera is None); "
                         "for the simulator use e.g. sim:thesis:camera=1")
    slam_params.setdefault("record", True)  # the feature-level details --rerun shows (cheap)
    params = _params(**slam_params)
    slam = MonoSLAM(Camera(cam.K, cam.dist, cam.width, cam.height), params)
    n = len(cam) if max_frames is None else min(len(cam), int(max_frames))
    res = []
    with single_thread_blas():
        for i in range(n):
            img = cam.frame(i)
            if img.ndim == 3:
                import cv2

                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            res.append(slam.step(np.ascontiguousarray(img, np.uint8), float(cam.t[i])))
    keys = ("n_features", "n_visible", "n_searched", "n_matched", "n_inliers", "n_added")
    extras = {k: np.array([getattr(r, k) for r in res], int) for k in keys}
    extras["position_slam"] = np.array([r.r for r in res])
    extras["seconds"] = np.array([r.seconds for r in res])
    if params.record:
        feats = np.empty(n, dtype=object)
        for i, r in enumerate(res):
            feats[i] = dict(r.extras["features"], frame=i, t=float(cam.t[i]), r=r.r, q_wc=r.q_wc)
        extras["features"] = feats
    valid = extras["n_inliers"] >= 3
    valid[0] = True
    q = rot.canonical(np.array([r.q_wc for r in res]))
    cov = np.array([r.cov_rot for r in res])
    log.info("monoslam: %d images, %.1f fps, map %d features at the end", n,
             n / max(extras["seconds"].sum(), 1e-9), extras["n_features"][-1])
    return OrientationTrack(cam.t[:n].copy(), q, cov, "slam", valid, extras, "monoslam")


def camera_truth(sequence: Sequence) -> OrientationTrack:
    """The camera's true pose at the truth's stamps: ``q_nav_cam = q_nb ⊗ q_imu_cam`` and the
    camera centre ``p_nb + R_nb p_imu_cam`` (``extras["position"]``, when the truth has
    positions) — the ``truth=`` file of the ``slamfile`` kind, which takes the camera's truth."""
    cam, truth = sequence.camera, sequence.truth
    if truth is None or cam is None or cam.q_imu_cam_wxyz is None:
        raise ValueError(f"{sequence.name}: the camera's truth needs the truth and the camera's mount "
                         "(camera.q_imu_cam_wxyz)")
    q = rot.normalize(rot.mul(truth.quat_wxyz, cam.q_imu_cam_wxyz))
    extras = {}
    if "position" in truth.extras:
        p_ic = np.zeros(3) if cam.p_imu_cam is None else np.asarray(cam.p_imu_cam, float)
        extras["position"] = truth.extras["position"] + rot.rotate(truth.quat_wxyz,
                                                                   np.broadcast_to(p_ic, (len(truth), 3)))
    return OrientationTrack(truth.t, q, frame=truth.frame, valid=truth.valid, extras=extras, name="camera_truth")


def with_monoslam(sequence: Sequence, **kw) -> Sequence:
    """``sequence`` with ``slam`` replaced by MonoSLAM's own output (for fusion / smoother)."""
    return dataclasses.replace(sequence, slam=monoslam_track(sequence, **kw))


def _alignment_cov(ref: OrientationTrack, body: OrientationTrack, al, use_ref_cov: bool) -> np.ndarray:
    """Covariance the fitted ``q_nav_slam`` adds (body frame, right perturbation, per sample).

    The SLAM's own covariance is relative to its first camera frame (zero there); the aligned
    track also carries the alignment's error, a constant nav-frame rotation ``Exp(δa)`` on the
    left, i.e. ``R_nbᵀ δa`` on the right. ``δa`` inherits the reference's error: with the AHRS as
    reference, its mean covariance over the window (mapped to the nav frame); with the truth,
    the fit's RMS residual (isotropic)."""
    t0, t1 = al.window_s
    if use_ref_cov and ref.cov is not None:
        m = (ref.t >= t0) & (ref.t <= t1)
        m = m if m.any() else np.ones(len(ref), bool)
        R = rot.to_matrix(ref.quat_wxyz[m])
        Sa = np.mean(R @ ref.cov[m] @ np.swapaxes(R, 1, 2), axis=0)
    else:
        Sa = np.eye(3) * float(al.info.get("world_rms_rad", 0.0)) ** 2 / 3.0
    Rb = rot.to_matrix(body.quat_wxyz)
    out = np.swapaxes(Rb, 1, 2) @ Sa @ Rb
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _first_frame_alignment(truth: OrientationTrack, track: OrientationTrack, q_ic: np.ndarray):
    """``q_nav_slam`` from the first image alone: a monocular SLAM's world *is* its first camera
    frame, so ``q_nav_slam = q_nb(t0) ⊗ q_imu_cam ⊗ q_slam_cam(t0)⁻¹`` (exact up to the truth's
    own error at t0; nothing fitted afterwards, so drift shows in full)."""
    from ..alignment import Alignment

    t0 = float(track.t[0])
    if not truth.t[0] <= t0 <= truth.t[-1]:
        raise ValueError(f"monoslam align='first': the first image (t={t0:.3f} s) is outside the truth's "
                         f"span [{truth.t[0]:.3f}, {truth.t[-1]:.3f}] s")
    q_nb0 = resample(truth, np.array([t0]))[0][0]
    q = rot.normalize(rot.mul(rot.mul(q_nb0, q_ic), rot.conj(track.quat_wxyz[0])))
    return Alignment(q, rot.normalize(np.asarray(q_ic, float)), (t0, t0), "known", "first frame",
                     {"world_rms_rad": 0.0})


def run_monoslam(sequence: Sequence, *, align: str | None = None, window_s: float | None = None,
                 estimate_camera_to_imu: bool = False, max_frames: int | None = None,
                 **slam_params) -> OrientationTrack:
    """The ``monoslam`` method: MonoSLAM's orientation as the IMU body's in the navigation frame.

    ``align`` — how the SLAM's world (its first camera frame) is put into the navigation frame:
    ``"ahrs"`` (fit ``q_nav_slam`` against the thesis's AHRS EKF over the initial window,
    default ``window_s`` = the sequence's initial rest when known, else :func:`auto_window`; the
    default when the sequence has an IMU; no truth used); ``"first"`` (the truth's body at the
    first image times the camera calibration: the SLAM's world is its first camera frame; the
    default for a camera-only recording, an oracle with one sample); ``"fit"`` (the best-fit
    constant rotation against the truth over the whole span, an oracle that hides a constant
    offset of the drift); ``"truth"`` (the best fit over the initial window only).
    ``estimate_camera_to_imu``: fit the camera -> IMU rotation by hand-eye instead of using the
    camera's calibration. ``cov``: the SLAM's reported covariance (body frame) plus the
    alignment's (:func:`_alignment_cov`). Output at the IMU stamps inside the camera's span, or at
    the images' stamps for a camera-only sequence.
    """
    if align is None:
        align = "ahrs" if sequence.imu is not None else "first"
    if align not in ("ahrs", "truth", "first", "fit"):
        raise ValueError(f"monoslam: align={align!r}; expected 'ahrs', 'first', 'fit' or 'truth'")
    if align == "ahrs" and sequence.imu is None:
        raise ValueError(f"{sequence.name}: monoslam align='ahrs' needs an IMU (camera-only recording); "
                         "use align=first or align=fit (against the truth)")
    if align != "ahrs" and sequence.truth is None:
        raise ValueError(f"{sequence.name}: monoslam align={align!r} needs the sequence's truth")
    track = monoslam_track(sequence, max_frames=max_frames, **slam_params)
    if align == "ahrs":
        from .. import estimators

        ref = estimators.run("ahrs-ekf", sequence)
    else:
        ref = sequence.truth
    q_ic = None if estimate_camera_to_imu else sequence.camera.q_imu_cam_wxyz
    if align == "first":
        if q_ic is None:
            raise ValueError(f"{sequence.name}: monoslam align='first' needs the camera-to-IMU rotation "
                             "(the camera calibration's q_imu_cam_wxyz)")
        al = _first_frame_alignment(ref, track, q_ic)
    else:
        if align == "fit":
            window_s = float(track.t[-1] - track.t[0])
        elif window_s is None and q_ic is not None:
            rest = sequence.meta.get("sim", {}).get("rest_s") or sequence.meta.get("rest_s")
            window_s = float(rest) if rest else min(10.0, float(track.t[-1] - track.t[0]))
        al = fit_alignment(ref, track, window_s=window_s, q_imu_cam_wxyz=q_ic)
    body = apply_alignment(track, al, sequence.nav_frame)
    body.cov = body.cov + _alignment_cov(ref, body, al, use_ref_cov=(align == "ahrs"))
    # the IMU stamps the images cover (outside them the SLAM says nothing; scoring uses the span)
    if sequence.imu is None:
        out = body
        out.name = "monoslam"
        out.extras["alignment_q_nav_slam_wxyz"] = np.broadcast_to(al.q_nav_slam_wxyz, (len(out), 4)).copy()
        return out
    t = sequence.imu.t
    t = t[(t >= body.t[0]) & (t <= body.t[-1])]
    if t.size < 2:
        raise ValueError(f"{sequence.name}: the camera's span [{body.t[0]:.3f}, {body.t[-1]:.3f}] s holds "
                         "fewer than two IMU samples")
    q, cov, inside = resample(body, t)
    idx = np.clip(np.searchsorted(body.t, t, side="right") - 1, 0, len(body) - 1)
    valid = inside & body.valid[idx]
    extras = {k: v[idx] for k, v in track.extras.items()}
    out = OrientationTrack(t.copy(), rot.normalize(q), cov, sequence.nav_frame, valid, extras, "monoslam")
    out.extras["alignment_q_nav_slam_wxyz"] = np.broadcast_to(al.q_nav_slam_wxyz, (len(t), 4)).copy()
    return out
