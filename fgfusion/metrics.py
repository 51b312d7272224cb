"""Errors against truth, the thesis's covariance metric and consistency (the one metrics module).

Definitions (BROAD's, Laidig et al. 2021; z is the navigation frame's vertical axis, which holds
for NED and ENU alike):

* error quaternion in the navigation frame ``e = q_est ⊗ q_ref⁻¹``;
* total ``2·acos|e_w|`` (computed as ``2·atan2(|e_v|, |e_w|)``: exact at tiny angles), heading
  ``2·atan|e_z / e_w|``, inclination ``2·acos √(e_w² + e_z²)`` (computed as
  ``2·atan2(√(e_x² + e_y²), √(e_w² + e_z²))``, likewise);
* RMSE over the scored samples (truth valid, and the caller's mask, e.g. BROAD's ``movement``);
* per-axis Euler errors (the thesis's tables): ZYX angles of estimate minus truth, wrapped;
* the thesis's metric (tables 5.2–5.8): the mean over time of the trace of the 4×4 quaternion
  error covariance, over the estimate's own samples that fall on scored samples (the RMSE's). For a 3×3 rotation-error covariance Σ, ``δq ≈ [0, δθ/2]`` gives
  ``trace(P_q) = trace(Σ)/4`` (:func:`quat_trace_from_rotcov`);
* NEES with the right perturbation ``q_true = q_est ⊗ Exp(δθ)``: ``δθᵀ Σ⁻¹ δθ`` (3 DoF, so its
  mean is 3 for a consistent estimator).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from . import rotations as rot
from .types import OrientationTrack

__all__ = [
    "error_quaternion", "total_error", "heading_error", "inclination_error", "angle_errors", "rmse",
    "euler_errors", "quat_trace_from_rotcov", "mean_cov_trace", "nees", "Scores", "score",
    "resample",
]


def error_quaternion(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """``e = q_est ⊗ q_ref⁻¹`` (earth-frame error), sign fixed to e_w ≥ 0."""
    return rot.canonical(rot.mul(q_est, rot.conj(q_ref)))


def total_error(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    return rot.angle_between(q_est, q_ref)  # the angle of e = q_est ⊗ q_ref⁻¹


def heading_error(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    e = error_quaternion(q_est, q_ref)
    return 2.0 * np.arctan(np.abs(e[..., 3] / np.maximum(np.abs(e[..., 0]), 1e-300)))


def inclination_error(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """BROAD's ``2·acos √(e_w² + e_z²)``, computed as ``2·atan2(√(e_x² + e_y²), √(e_w² + e_z²))``
    (``rotations.rotation_angle``: the arccos is blind below ~1e-6°): the angle by which e tilts
    the vertical."""
    e = error_quaternion(q_est, q_ref)
    w, x, y, z = np.moveaxis(e, -1, 0)
    return rot.rotation_angle(np.sqrt(w * w + z * z), np.sqrt(x * x + y * y))


def angle_errors(q_est: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(total, heading, inclination) errors (rad) from one error quaternion: the three functions
    above in one pass (a tuning sweep scores tens of thousands of runs). The total as
    :func:`total_error` and the inclination as :func:`inclination_error` (``rotations.rotation_angle``:
    exact to round-off at tiny angles, where ``2·acos|e_w|`` is blind below ~1e-6°)."""
    # e = q_est ⊗ q_ref* component by component (rotations.relative_parts); the angles use |w|,
    # so e's sign fix is moot
    w, x, y, z = rot.relative_parts(q_est, q_ref)
    w, z = np.abs(w), np.abs(z)
    xy2 = x * x + y * y
    total = rot.rotation_angle(w, np.sqrt(xy2 + z * z))
    heading = 2.0 * np.arctan(z / np.maximum(w, 1e-300))
    incl = rot.rotation_angle(np.sqrt(w * w + z * z), np.sqrt(xy2))
    return total, heading, incl


def rmse(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def euler_errors(q_est: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw differences (rad), each wrapped to (−π, π]."""
    return rot.wrap_angle(rot.euler_zyx(q_est) - rot.euler_zyx(q_ref))


def quat_trace_from_rotcov(cov: np.ndarray) -> np.ndarray:
    """Trace of the 4×4 quaternion covariance equivalent to a 3×3 rotation-error covariance."""
    return np.trace(cov, axis1=-2, axis2=-1) / 4.0


def mean_cov_trace(track: OrientationTrack, mask: np.ndarray | None = None) -> float | None:
    """The thesis's metric (rad²): mean over samples of trace(P_q). A track may carry the exact
    4×4 trace as ``extras["quat_cov_trace"]`` (the thesis EKF does); otherwise it is mapped from
    the 3×3 covariance."""
    if "quat_cov_trace" in track.extras:
        tr = np.asarray(track.extras["quat_cov_trace"], dtype=float)
    elif track.cov is not None:
        tr = quat_trace_from_rotcov(track.cov)
    else:
        return None
    if mask is not None:
        tr = tr[mask]
    return float(np.mean(tr)) if tr.size else None


def _scored_own_samples(est: OrientationTrack, t_ref: np.ndarray, use: np.ndarray) -> np.ndarray:
    """(len(est),) bool: the estimate's valid samples, inside the reference's span, whose nearest
    reference sample is scored on the truth's side (``use``: valid, in the mask). Same time
    stamps: ``use`` itself (and est.valid)."""
    if est.t.shape == t_ref.shape and np.array_equal(est.t, t_ref):
        return use & est.valid
    te = est.t
    nxt = np.clip(np.searchsorted(t_ref, te, side="left"), 0, len(t_ref) - 1)
    prv = np.clip(nxt - 1, 0, len(t_ref) - 1)
    nearest = np.where(np.abs(te - t_ref[prv]) <= np.abs(t_ref[nxt] - te), prv, nxt)
    return (te >= t_ref[0]) & (te <= t_ref[-1]) & est.valid & use[nearest]


def nees(q_est: np.ndarray, cov: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared per sample (right perturbation)."""
    d = rot.log(rot.mul(rot.conj(q_est), q_ref))
    sol = np.linalg.solve(cov, d[..., None])[..., 0]
    return np.sum(d * sol, axis=-1)


def resample(track: OrientationTrack, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Quaternions (slerp) and covariances (previous sample) of ``track`` at times ``t``.

    Returns ``(quat_wxyz, cov or None, inside)``; ``inside`` marks the times within the track's
    span whose neighbouring samples are both ``valid`` (outside it nothing is extrapolated and
    the quaternions are the end values)."""
    t = np.asarray(t, dtype=float)
    if track.t.shape == t.shape and np.array_equal(track.t, t):
        return track.quat_wxyz, track.cov, track.valid.copy()
    tc = np.clip(t, track.t[0], track.t[-1])
    nxt = np.clip(np.searchsorted(track.t, tc, side="left"), 0, len(track) - 1)
    prv = np.clip(np.searchsorted(track.t, tc, side="right") - 1, 0, len(track) - 1)
    inside = (t >= track.t[0]) & (t <= track.t[-1]) & track.valid[nxt] & track.valid[prv]
    if len(track) == 1:
        q = np.repeat(track.quat_wxyz, len(t), axis=0)
    else:
        q = rot.xyzw_to_wxyz(Slerp(track.t, Rotation.from_quat(rot.wxyz_to_xyzw(track.quat_wxyz)))(tc).as_quat())
    cov = None
    if track.cov is not None:
        idx = np.clip(np.searchsorted(track.t, tc, side="right") - 1, 0, len(track) - 1)
        cov = track.cov[idx]
    return q, cov, inside


@dataclass
class Scores:
    total_rmse_deg: float
    heading_rmse_deg: float
    inclination_rmse_deg: float
    roll_rmse_deg: float
    pitch_rmse_deg: float
    yaw_rmse_deg: float
    mean_cov_trace_rad2: float | None
    nees_mean: float | None
    samples: int
    heading_offset_deg: float | None = None  # set when scored with align_heading

    def as_dict(self) -> dict:
        return asdict(self)


def is_truth_name(name: str) -> bool:
    """Loaders name a ground-truth track ``"truth"`` or ``"<sequence>:truth"`` (Sequence does too)."""
    return name == "truth" or name.endswith(":truth")


def _check_score_arguments(est, truth) -> None:
    for label, tr in (("est", est), ("truth", truth)):
        if not isinstance(tr, OrientationTrack):
            hint = f" (pass sequence.{label if label == 'truth' else 'truth as truth'})" \
                if type(tr).__name__ == "Sequence" else ""
            raise TypeError(f"score(est, truth): {label} must be an OrientationTrack, "
                            f"got {type(tr).__name__}{hint}")
    if is_truth_name(est.name) and not is_truth_name(truth.name):
        raise ValueError(f"score(est, truth): the first argument is a truth track ({est.name!r}) and the "
                         f"second an estimate ({truth.name!r}); the estimate comes first")


def best_heading_offset(q_est: np.ndarray, q_ref: np.ndarray) -> float:
    """The constant rotation about the navigation frame's vertical (z, in NED and ENU alike)
    that best maps an estimate onto the reference, ``q_ref ≈ Rz(ψ) ⊗ q_est`` (chordal least
    squares, :func:`fgfusion.rotations.best_z_rotation`); returns ψ (rad). What a VIO
    evaluation's "posyaw" alignment does for the orientation: the heading of an estimate without
    a heading reference is a gauge freedom."""
    return rot.best_z_rotation(q_est, q_ref)


def rotate_heading(q_wxyz: np.ndarray, psi_rad: float) -> np.ndarray:
    """``Rz(ψ) ⊗ q``: the track turned about the navigation frame's vertical."""
    return rot.mul(rot.z_rotation(psi_rad), np.asarray(q_wxyz, dtype=float))


def score(est: OrientationTrack, truth: OrientationTrack, mask: np.ndarray | None = None, *,
          align_heading: bool = False, euler: bool = True) -> Scores:
    """Score ``est`` against ``truth`` at the truth's time stamps.

    Scored samples: truth ``valid``, estimate ``valid`` (inside its time span, both neighbours
    valid), and ``mask`` (truth-length, e.g. BROAD's movement) where given. ``samples`` says how
    many were scored, so an estimator that gives up on part of a sequence shows it. Both tracks
    must be in the same navigation frame. ``euler=False`` leaves the per-axis Euler errors out
    (NaN): a tuning sweep needs only BROAD's three and the Euler conversion is a third of the cost.

    ``align_heading``: score after turning the estimate by the best constant heading offset
    (:func:`best_heading_offset` over the scored samples) — for estimates whose heading is a gauge
    freedom (no magnetometer: ``extras["heading_free"]``); ``heading_offset_deg`` reports it.
    """
    _check_score_arguments(est, truth)
    if est.frame != truth.frame:
        raise ValueError(f"cannot score: estimate is in frame {est.frame!r}, truth in {truth.frame!r}")
    q, cov, inside = resample(est, truth.t)
    scored_truth = truth.valid.copy()  # the truth's side: valid and in the caller's mask
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != truth.t.shape:
            raise ValueError(f"score mask: expected shape {truth.t.shape}, got {mask.shape}")
        scored_truth &= mask
    use = scored_truth & inside
    qe, qr = q[use], truth.quat_wxyz[use]
    psi = None
    if align_heading and use.any():
        psi = best_heading_offset(qe, qr)
        qe = rotate_heading(qe, psi)
    deg = np.degrees
    if not euler:
        eul = np.full((1, 3), np.nan)
    else:
        eul = euler_errors(qe, qr) if use.any() else np.zeros((0, 3))
    # the covariance metric over the estimate's own samples that stand at scored truth samples
    # (the same rest phases, invalid truth and caller's mask left out as for the RMSE)
    cov_mask = None
    if est.cov is not None or "quat_cov_trace" in est.extras:
        cov_mask = _scored_own_samples(est, truth.t, use if est.t.shape == truth.t.shape else scored_truth)
    nees_mean = None
    if cov is not None and use.any():
        nees_mean = float(np.mean(nees(qe, cov[use], qr)))
    tot, head, incl = angle_errors(qe, qr)
    return Scores(
        total_rmse_deg=deg(rmse(tot)),
        heading_rmse_deg=deg(rmse(head)),
        inclination_rmse_deg=deg(rmse(incl)),
        roll_rmse_deg=deg(rmse(eul[:, 0])),
        pitch_rmse_deg=deg(rmse(eul[:, 1])),
        yaw_rmse_deg=deg(rmse(eul[:, 2])),
        mean_cov_trace_rad2=mean_cov_trace(est, cov_mask),
        nees_mean=nees_mean,
        samples=int(use.sum()),
        heading_offset_deg=None if psi is None else float(np.degrees(psi)),
    )
