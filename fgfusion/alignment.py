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
from .types import OrientationTrack, Sequence

log = logging.getLogger(__name__)

__all__ = ["fit_rotation", "relative_rotation_pairs", "estimate_camera_to_imu",
           "estimate_world_to_nav", "estimate_time_offset", "detect_slam_failures", "world_tilt",
           "Alignment", "align", "apply_alignment", "auto_window", "gyro_track"]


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
                           lag_s: float | tuple = 0.5, min_angle_rad: float = np.radians(2.0),
                           max_angle_rad: float | None = None, min_conditioning: float = 1e-3,
                           min_pairs: int = 2) -> dict:
    """Hand-eye calibration on rotations: ``q_imu_cam`` from synchronised body (``q_nb``) and
    camera (``q_slam_cam``) orientations at times ``t``. ``lag_s``: one lag or several whose
    pairs are pooled; pairs whose camera rotation is outside ``[min_angle_rad, max_angle_rad]``
    are left out (noise-dominated / near π, where the rotation vector is ill-defined). Fails
    (ValueError) below ``min_pairs`` pairs or ``min_conditioning``. Returns a dict with
    ``q_imu_cam_wxyz``, ``rms_rad`` (residual of the rotation-vector fit), ``pairs``, ``conditioning``."""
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
    cond = _conditioning(vb)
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
    return {"q_imu_cam_wxyz": q, "rms_rad": rms, "pairs": len(va), "conditioning": cond}


def world_tilt(q_nav_slam: np.ndarray) -> tuple[float, int]:
    """How far the SLAM world's z axis is from the navigation frame's vertical under
    ``q_nav_slam``: ``(angle_rad, sign)`` with ``sign`` +1 when it maps to +z, −1 to −z (a z-up
    SLAM world in a z-down NED frame)."""
    z = rot.to_matrix(np.asarray(q_nav_slam, dtype=float))[:, 2]
    sign = 1 if z[2] >= 0 else -1
    return float(np.arccos(np.clip(sign * z[2], -1.0, 1.0))), sign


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
                          gravity: str = "free", tilt_tol_rad: float = np.radians(5.0),
                          heading_mask: np.ndarray | None = None) -> dict:
    """``q_nav_slam`` from synchronised samples of ``q_nb ⊗ q_imu_cam ⊗ q_slam_cam⁻¹``.

    ``gravity="free"``: their least-squares (Markley) average — every axis from the reference,
    so the fit inherits the reference's (an AHRS's) tilt errors. ``"aligned"``: the SLAM world is
    gravity-aligned (a VI-SLAM's is), so ``q_nav_slam`` is a heading (plus a z flip for z-up vs
    z-down): only the heading is fitted (:func:`fgfusion.rotations.best_z_rotation`), the
    vertical is the SLAM's own. ``"auto"``: "aligned" when the free fit's tilt is below
    ``tilt_tol_rad``. ``heading_mask``: the samples the heading is fitted on (e.g. only the
    start, where a reference without a magnetometer has not drifted yet); default all.
    Returns ``q_nav_slam_wxyz``, ``rms_rad`` (of the samples from it), ``samples``, ``tilt_rad``
    (of the free fit) and ``gravity`` (what was used)."""
    if gravity not in ("free", "aligned", "auto"):
        raise ValueError(f"gravity: expected 'free', 'aligned' or 'auto', got {gravity!r}")
    samples = rot.mul(rot.mul(q_nb, q_imu_cam), rot.conj(q_slam_cam))
    hm = np.ones(len(samples), bool) if heading_mask is None else np.asarray(heading_mask, bool)
    if hm.sum() < 1:
        hm = np.ones(len(samples), bool)
    q = rot.average(samples[hm])
    tilt, _ = world_tilt(q)
    used = gravity
    if gravity == "auto":
        used = "aligned" if tilt <= tilt_tol_rad else "free"
    if used == "aligned":
        if tilt > tilt_tol_rad:
            log.warning("world alignment: the SLAM world is said to be gravity-aligned, but the free fit "
                        "tilts it %.1f° from the vertical (check the frame: z up/down, body vs camera)",
                        np.degrees(tilt))
        level = _level(q)
        psi = rot.best_z_rotation(np.broadcast_to(level, samples[hm].shape), samples[hm])
        q = rot.normalize(rot.mul(rot.z_rotation(psi), level))
    ang = rot.angle_between(samples[hm], q[None])  # over the samples the fit used
    return {"q_nav_slam_wxyz": q, "rms_rad": float(np.sqrt(np.mean(ang**2))), "samples": len(samples),
            "tilt_rad": tilt, "gravity": used}


def _interpolator(track: OrientationTrack):
    """``t -> q`` by slerp (clamped to the span); cached on the track: the offset search and the
    failure detection evaluate it hundreds of times."""
    f = getattr(track, "_slerp_cache", None)
    if f is None:
        from scipy.spatial.transform import Slerp
        s = Slerp(track.t, Rotation.from_quat(rot.wxyz_to_xyzw(track.quat_wxyz)))
        t0, t1 = track.t[0], track.t[-1]

        def f(t):
            return rot.xyzw_to_wxyz(s(np.clip(t, t0, t1)).as_quat())
        track._slerp_cache = f
    return f


def _pair_residuals(rel_ref: OrientationTrack, t_slam: np.ndarray, q_slam_cam: np.ndarray,
                    q_imu_cam: np.ndarray, offset_s: float, i0: np.ndarray, i1: np.ndarray) -> np.ndarray:
    """Angles between the reference's relative rotation over ``[t_i0 + δ, t_i1 + δ]`` and the
    SLAM's over ``[t_i0, t_i1]`` mapped into the body (``q_ic B q_ic⁻¹``)."""
    qa = _interpolator(rel_ref)(np.concatenate([t_slam[i0], t_slam[i1]]) + offset_s)
    a = rot.mul(rot.conj(qa[:len(i0)]), qa[len(i0):])
    b = rot.mul(rot.mul(q_imu_cam, rot.mul(rot.conj(q_slam_cam[i0]), q_slam_cam[i1])), rot.conj(q_imu_cam))
    return rot.angle_between(a, b)


def _consecutive_pairs(t: np.ndarray, valid: np.ndarray, max_pair_s: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.flatnonzero(valid)
    if len(v) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    i0, i1 = v[:-1], v[1:]
    ok = (t[i1] - t[i0]) <= max_pair_s
    return i0[ok], i1[ok]


def estimate_time_offset(rel_ref: OrientationTrack, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         max_offset_s: float = 0.25, max_pair_s: float = 2.0,
                         min_rate_rad_s: float = np.radians(2.0)) -> dict:
    """The SLAM-to-IMU clock offset δ (s): the pose the SLAM stamps ``t`` is the body's at IMU
    time ``t + δ`` (Kalibr's ``timeshift_cam_imu`` sign). A 1-D search: δ minimises the summed
    squared angle between the gyro's relative rotations (``rel_ref``, e.g. :func:`gyro_track`)
    over consecutive SLAM intervals shifted by δ and the SLAM's own (a coarse 2 ms grid over
    ±``max_offset_s``, then a parabola through the best point and its neighbours, refined twice
    on a finer grid). Intervals where the camera turns slower than ``min_rate_rad_s`` carry no
    timing information and are left out; the 10 % largest residuals too (outlier poses).

    Returns ``offset_s``, ``sigma_s`` (from the cost's curvature and its residual, a Gauss-Newton
    variance), ``pairs`` and ``residual_rad`` (RMS at the optimum)."""
    t = slam.t
    i0, i1 = _consecutive_pairs(t, slam.valid & (t >= rel_ref.t[0] + max_offset_s)
                                & (t <= rel_ref.t[-1] - max_offset_s), max_pair_s)
    if len(i0) >= 3:
        rate = rot.angle_between(slam.quat_wxyz[i0], slam.quat_wxyz[i1]) / (t[i1] - t[i0])
        fast = rate >= min_rate_rad_s
        i0, i1 = i0[fast], i1[fast]
    if len(i0) < 5:
        raise ValueError(f"time offset: {len(i0)} SLAM intervals with rotation (> "
                         f"{np.degrees(min_rate_rad_s):.0f}°/s) inside the IMU's span; at least 5 are needed")
    r0 = _pair_residuals(rel_ref, t, slam.quat_wxyz, q_imu_cam, 0.0, i0, i1)
    keep = r0 <= np.quantile(r0, 0.9)
    i0, i1 = i0[keep], i1[keep]

    def cost(d):
        r = _pair_residuals(rel_ref, t, slam.quat_wxyz, q_imu_cam, d, i0, i1)
        return float(np.sum(r**2))

    step = 0.002
    grid = np.arange(-max_offset_s, max_offset_s + step / 2, step)
    for _ in range(3):
        c = np.array([cost(d) for d in grid])
        j = int(np.clip(np.argmin(c), 1, len(grid) - 2))
        c0, c1, c2 = c[j - 1], c[j], c[j + 1]
        den = c0 - 2 * c1 + c2
        best = grid[j] + (0.5 * step * (c0 - c2) / den if den > 0 else 0.0)
        step /= 8
        grid = best + step * np.arange(-8, 9)
    curv = den / (8 * step) ** 2  # d²cost/dδ² at the optimum (the last grid's step before /8)
    n = len(i0)
    res = cost(best)
    sigma = float(np.sqrt(2.0 * res / max(n - 1, 1) / curv)) if curv > 0 else float("inf")
    return {"offset_s": float(best), "sigma_s": sigma, "pairs": n, "residual_rad": float(np.sqrt(res / n))}


def detect_slam_failures(rel_ref: OrientationTrack, slam: OrientationTrack, q_imu_cam: np.ndarray, *,
                         jump_rad: float = np.radians(4.0), drift_rad_per_s: float = np.radians(0.5),
                         offset_s: float = 0.0) -> dict:
    """Tracking losses, re-initialisations and single bad poses, from the disagreement of
    consecutive SLAM poses with the gyro (``rel_ref``) over the same interval.

    For consecutive valid samples i, j the residual angle between the SLAM's and the gyro's
    relative rotation is compared with ``jump_rad + drift_rad_per_s · (t_j − t_i)`` (the gyro's
    own drift over a long tracking loss). Above it: when the sample after j agrees with i again,
    j alone is an **outlier** (a flipped or wild pose: marked invalid); otherwise the SLAM's
    world **jumped** (a re-initialisation): a new segment starts at j, to be aligned on its own.
    Returns ``segment`` (N,) int (−1 for invalid samples), ``outlier`` (N,) bool, ``segments``,
    ``outliers``, ``gaps`` (intervals longer than 5× the median, i.e. tracking lost) and
    ``breaks`` (the times at which new segments start)."""
    t, q = slam.t, slam.quat_wxyz
    n = len(t)
    valid = slam.valid & (t + offset_s >= rel_ref.t[0]) & (t + offset_s <= rel_ref.t[-1])
    outlier = np.zeros(n, bool)
    v = list(np.flatnonzero(valid))
    seg = np.full(n, -1, int)
    if not v:
        return {"segment": seg, "outlier": outlier, "segments": 0, "outliers": 0, "gaps": 0, "breaks": []}

    def bad(i, j):
        r = _pair_residuals(rel_ref, t, q, q_imu_cam, offset_s, np.array([i]), np.array([j]))[0]
        return r > jump_rad + drift_rad_per_s * (t[j] - t[i])

    cur, s_id, breaks = v[0], 0, []
    seg[cur] = 0
    k = 1
    while k < len(v):
        j = v[k]
        if not bad(cur, j):
            seg[j] = s_id
            cur = j
            k += 1
            continue
        nxt = v[k + 1] if k + 1 < len(v) else None
        if nxt is not None and not bad(cur, nxt):
            outlier[j] = True  # j alone disagrees: a bad pose
            k += 1
            continue
        s_id += 1  # the world moved: a new segment from j
        breaks.append(float(t[j]))
        seg[j] = s_id
        cur = j
        k += 1
    dts = np.diff(t[valid])
    gaps = int(np.sum(dts > 5 * np.median(dts))) if len(dts) > 2 else 0
    return {"segment": seg, "outlier": outlier, "segments": s_id + 1, "outliers": int(outlier.sum()),
            "gaps": gaps, "breaks": breaks}


@dataclass
class Alignment:
    """The constant rotations between a SLAM stream and the navigation frame, how they were
    obtained, and what the stream needed on the way.

    ``q_nav_slam_wxyz`` is the first segment's world rotation; a SLAM that re-initialised has one
    per segment (``segment_q_nav_slam_wxyz``, ``segment`` per sample, −1 = not used).
    ``time_offset_s``: the SLAM's stamp t is the body's pose at IMU time t + δ. ``outlier``: the
    samples found to be single bad poses (left out)."""

    q_nav_slam_wxyz: np.ndarray
    q_imu_cam_wxyz: np.ndarray
    window_s: tuple[float, float] = (float("nan"), float("nan"))
    camera_to_imu: str = "estimated"  # "estimated" | "known" | "identity"
    world_to_nav: str = "estimated"  # "estimated" | "identity" (align=False)
    info: dict = field(default_factory=dict)
    time_offset_s: float = 0.0
    segment: np.ndarray | None = None
    segment_q_nav_slam_wxyz: np.ndarray | None = None
    outlier: np.ndarray | None = None

    def summary(self) -> str:
        """One line for the bench row and the log."""
        i = self.info
        parts = [{"identity": "poses of the IMU body (camera-to-IMU = identity)",
                  "known": "camera poses, camera-to-IMU from the calibration",
                  "estimated": "camera-to-IMU estimated (hand-eye)"}.get(self.camera_to_imu, self.camera_to_imu)]
        if self.camera_to_imu == "estimated" and "hand_eye_from_identity_deg" in i:
            parts[-1] += f", {i['hand_eye_from_identity_deg']:.2f}° from identity"
        if self.world_to_nav == "identity":
            parts.append("world = nav (not aligned)")
        elif self.world_to_nav != "estimated":
            parts.append(f"world {self.world_to_nav}")
        else:
            g = i.get("world_gravity")
            parts.append("world gravity-aligned: heading fitted" if g == "aligned" else "world fitted on 3 axes")
            parts.append(f"world residual {np.degrees(i.get('world_rms_rad', np.nan)):.2f}°")
        if "time_offset_sigma_s" in i:
            parts.append(f"time offset {1e3 * self.time_offset_s:+.1f} ± {1e3 * i['time_offset_sigma_s']:.1f} ms")
        elif self.time_offset_s:
            parts.append(f"time offset {1e3 * self.time_offset_s:+.1f} ms (given)")
        if self.segment_q_nav_slam_wxyz is not None and len(self.segment_q_nav_slam_wxyz) > 1:
            parts.append(f"{len(self.segment_q_nav_slam_wxyz)} segments (re-initialisations)")
        if self.outlier is not None and self.outlier.any():
            parts.append(f"{int(self.outlier.sum())} outlier poses left out")
        return "; ".join(parts)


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


def _robust_hand_eye(q_rel: np.ndarray, q_sc: np.ndarray, ts: np.ndarray, lag_s: float,
                     min_angle_rad: float) -> dict:
    """:func:`estimate_camera_to_imu`, refitted once without the pairs more than 3× the median
    residual away (a re-initialisation or a bad pose spoils the pairs across it)."""
    he = estimate_camera_to_imu(q_rel, q_sc, ts, lag_s=lag_s, min_angle_rad=min_angle_rad)
    va, vb = relative_rotation_pairs(q_rel, q_sc, ts, lag_s, min_angle_rad)
    r = np.linalg.norm(va - rot.rotate(np.broadcast_to(he["q_imu_cam_wxyz"], (len(vb), 4)), vb), axis=1)
    keep = r <= 3 * max(np.median(r), 1e-4)
    if keep.sum() >= 5 and (~keep).any():
        q, rms = fit_rotation(va[keep], vb[keep])
        he.update(q_imu_cam_wxyz=q, rms_rad=rms, pairs=int(keep.sum()), dropped_pairs=int((~keep).sum()))
    return he


def _undetermined_axis(q_sc: np.ndarray, ts: np.ndarray, lag_s: float, min_angle_rad: float) -> np.ndarray:
    _, vb = relative_rotation_pairs(q_sc, q_sc, ts, lag_s, min_angle_rad)
    if len(vb) == 0:
        return np.array([np.nan] * 3)
    return np.linalg.svd(vb, full_matrices=False)[2][0]


def align(ref: OrientationTrack, slam: OrientationTrack, *, window_s: float | None = None,
          t_start: float | None = None, q_imu_cam_wxyz: np.ndarray | None = None,
          camera_to_imu: str | None = None, relative_ref: OrientationTrack | None = None,
          lag_s: float = 0.5, min_angle_rad: float = np.radians(2.0), gravity: str = "auto",
          heading_window_s: float | None = None, time_offset="none", failures: bool = True,
          fallback_q_imu_cam_wxyz: np.ndarray | None = None, warn_residual_deg: float = 5.0,
          world: bool = True) -> Alignment:
    """Estimate the alignment of a SLAM stream to the navigation frame.

    ``ref``: a body→nav orientation estimate (e.g. the AHRS EKF's); ``slam``: camera (or body)
    →SLAM-world orientations. ``window_s`` (from ``t_start``, default the SLAM's first sample;
    ``None`` = :func:`auto_window`) is where the hand-eye rotation is fitted.
    ``q_imu_cam_wxyz`` known → not fitted (``camera_to_imu`` names where it came from: "known" or
    "identity"); otherwise hand-eye, and when the motion leaves it undetermined (rotation about one
    axis only) ``fallback_q_imu_cam_wxyz`` is used with a warning naming the axis — without a
    fallback that is an error, never a silent drop. ``relative_ref``: a body orientation track for
    the relative rotations (hand-eye, time offset, failure checks; e.g. :func:`gyro_track`),
    default ``ref``.

    ``time_offset``: "none" (0), "auto" (:func:`estimate_time_offset`) or seconds. ``failures``:
    detect re-initialisations (each segment gets its own world rotation) and single bad poses
    (:func:`detect_slam_failures`). ``gravity``: the world fit's mode
    (:func:`estimate_world_to_nav`). ``heading_window_s``: fit each segment's heading only on its
    first seconds (for a reference without a magnetometer, whose heading drifts); None = all.
    A world residual above ``warn_residual_deg`` is warned about, naming what to check.
    ``world=False``: stop before the world fit (:func:`fit_world` does it later, e.g. against a
    smoother's initial estimate)."""
    rel = ref if relative_ref is None else relative_ref
    t0 = float(slam.t[0] if t_start is None else t_start)
    inside = slam.valid & (slam.t >= ref.t[0]) & (slam.t <= ref.t[-1])
    if inside.sum() < 3:
        raise ValueError(f"SLAM stream {slam.t[0]:.3f}–{slam.t[-1]:.3f} s and the IMU "
                         f"{ref.t[0]:.3f}–{ref.t[-1]:.3f} s overlap in {int(inside.sum())} valid SLAM samples; "
                         "at least 3 are needed (is the SLAM on the IMU's clock, in seconds?)")
    if window_s is None:
        window_s = auto_window(ref, slam, lag_s=lag_s, min_angle_rad=min_angle_rad)
    t1 = t0 + float(window_s)
    m = inside & (slam.t >= t0) & (slam.t <= t1)
    if m.sum() < 3:
        raise ValueError(f"alignment window [{t0:.3f}, {t1:.3f}] s holds {int(m.sum())} valid SLAM "
                         "samples inside the reference's span; at least 3 are needed")
    info: dict = {"window_samples": int(m.sum())}

    def hand_eye(offset):
        ts = slam.t[m]
        q_rel = _interpolator(rel)(ts + offset)
        return _robust_hand_eye(q_rel, slam.quat_wxyz[m], ts, lag_s, min_angle_rad)

    offset = 0.0 if time_offset in ("none", None) else (None if time_offset == "auto" else float(time_offset))
    how = camera_to_imu or ("known" if q_imu_cam_wxyz is not None else "estimated")
    if q_imu_cam_wxyz is not None:
        q_ic = rot.normalize(np.asarray(q_imu_cam_wxyz, dtype=float))
    else:
        try:
            he = hand_eye(offset or 0.0)
        except ValueError as exc:
            axis = _undetermined_axis(slam.quat_wxyz[m], slam.t[m], lag_s, min_angle_rad)
            msg = (f"camera-to-IMU rotation undetermined: the camera turned about one axis only "
                   f"(camera axis {np.round(axis, 2).tolist()}), so the mount's rotation about it is not "
                   "observable")
            if fallback_q_imu_cam_wxyz is None:
                raise ValueError(f"{msg}; pass camera_to_imu='known' (a calibration) or 'identity' "
                                 f"(poses of the IMU body) — {exc}") from None
            log.warning("%s; using the fallback (%s)", msg, "calibration or identity")
            q_ic, how = rot.normalize(np.asarray(fallback_q_imu_cam_wxyz, dtype=float)), "known"
            info["hand_eye_undetermined_axis_cam"] = axis
        else:
            q_ic = he["q_imu_cam_wxyz"]
            info.update({f"hand_eye_{k}": v for k, v in he.items() if k != "q_imu_cam_wxyz"})
    if offset is None:
        to = estimate_time_offset(rel, slam.subset(inside) if not inside.all() else slam, q_ic)
        offset = to["offset_s"]
        info.update(time_offset_sigma_s=to["sigma_s"], time_offset_pairs=to["pairs"],
                    time_offset_residual_rad=to["residual_rad"])
        if how == "estimated" and offset != 0.0:
            he = hand_eye(offset)  # the hand-eye again on the corrected stamps
            q_ic = he["q_imu_cam_wxyz"]
            info.update({f"hand_eye_{k}": v for k, v in he.items() if k != "q_imu_cam_wxyz"})
    if how == "estimated":
        info["hand_eye_from_identity_deg"] = float(np.degrees(2 * np.arccos(min(1.0, abs(q_ic[0])))))

    n = len(slam)
    if failures:
        fd = detect_slam_failures(rel, slam, q_ic, offset_s=offset)
        segment, outlier = fd["segment"], fd["outlier"]
        n_valid = int(inside.sum())
        if len(fd["breaks"]) + fd["outliers"] > max(3, 0.2 * n_valid):
            # not a SLAM that failed now and then: the stream disagrees with the gyro everywhere
            log.warning("SLAM: %d of %d poses disagree with the gyro's rotation between them; this is not "
                        "tracking failure but a convention: check the quaternion order (wxyz vs xyzw), "
                        "whether the poses are of the camera or the IMU body, the time unit; the stream "
                        "is used as one segment", len(fd["breaks"]) + fd["outliers"], n_valid)
            segment, outlier = np.where(inside, 0, -1), np.zeros(n, bool)
            fd = dict(fd, breaks=[], outliers=0)
            info["disagrees_with_gyro"] = True
        info.update(gaps=fd["gaps"], breaks=fd["breaks"])
        for tb in fd["breaks"]:
            log.warning("SLAM re-initialised (its world jumped) at t = %.3f s: a new segment, aligned on its own", tb)
        if fd["outliers"]:
            log.warning("SLAM: %d single poses disagree with the gyro (flipped or wild) and are left out: "
                        "indices %s", fd["outliers"], np.flatnonzero(outlier)[:20].tolist())
    else:
        segment = np.where(inside, 0, -1)
        outlier = np.zeros(n, bool)
    al = Alignment(np.array([1.0, 0, 0, 0]), q_ic, (t0, t1), how, "estimated", info,
                   time_offset_s=float(offset), segment=segment, outlier=outlier)
    if world:
        fit_world(ref, slam, al, gravity=gravity, heading_window_s=heading_window_s,
                  warn_residual_deg=warn_residual_deg)
    else:
        al.world_to_nav = "not fitted"
    log.info("SLAM alignment over [%.1f, %.1f] s: %s", t0, t1, al.summary())
    return al


def fit_world(ref: OrientationTrack, slam: OrientationTrack, al: Alignment, *, gravity: str = "auto",
              heading_window_s: float | None = None, warn_residual_deg: float = 10.0) -> Alignment:
    """Each segment's ``q_nav_slam`` (:func:`estimate_world_to_nav`) against ``ref``, with the
    alignment's camera-to-IMU rotation, time offset and segments; fills ``al`` in place."""
    q_ic, offset, segment, outlier = al.q_imu_cam_wxyz, al.time_offset_s, al.segment, al.outlier
    inside = slam.valid & ~outlier & (slam.t + offset >= ref.t[0]) & (slam.t + offset <= ref.t[-1])
    info = al.info
    q_nb_all = _interpolator(ref)(slam.t + offset)
    seg_q, rms_all, gused = [], [], "free"
    for sid in range(int(segment.max()) + 1 if (segment >= 0).any() else 0):
        sm = (segment == sid) & inside
        if sm.sum() == 0:
            seg_q.append(np.array([1.0, 0, 0, 0]))
            continue
        hm = None
        if heading_window_s is not None:
            ts = slam.t[sm]
            hm = ts <= ts[0] + heading_window_s
        wn = estimate_world_to_nav(q_nb_all[sm], slam.quat_wxyz[sm], q_ic, gravity=gravity, heading_mask=hm)
        seg_q.append(wn["q_nav_slam_wxyz"])
        rms_all.append(wn["rms_rad"])
        gused = wn["gravity"] if sid == 0 else gused
        if sid == 0:
            info.update(world_tilt_deg=float(np.degrees(wn["tilt_rad"])))
    world_rms = float(rms_all[0]) if rms_all else float("nan")
    info.update(world_rms_rad=world_rms, world_gravity=gused, segments=len(seg_q),
                outliers=int(outlier.sum()))
    if np.degrees(world_rms) > warn_residual_deg:
        log.warning("SLAM alignment residual %.1f° (> %.0f°): check the quaternion order (wxyz vs xyzw), "
                    "whether the poses are of the camera or the IMU body, and the SLAM's frame",
                    np.degrees(world_rms), warn_residual_deg)
    al.q_nav_slam_wxyz = seg_q[0] if seg_q else np.array([1.0, 0, 0, 0])
    al.segment_q_nav_slam_wxyz = np.array(seg_q)
    al.world_to_nav = "estimated"
    return al



def apply_alignment(slam: OrientationTrack, alignment: Alignment, nav_frame: str) -> OrientationTrack:
    """The SLAM stream as a body→nav track: ``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``,
    with each segment's own ``q_nav_slam``, the stamps moved by the time offset, and outlier poses
    (and samples in no segment) marked invalid.

    The SLAM's covariance is a right perturbation of ``q_slam_cam`` (camera frame); with
    ``q_slam_cam ⊗ Exp(δc)``, ``q_nb ⊗ Exp(R_ic δc)`` follows, so ``Σ_body = R_ic Σ_cam R_icᵀ``
    (the alignment rotations themselves are treated as exact)."""
    q_ic = alignment.q_imu_cam_wxyz
    n = len(slam)
    valid = slam.valid.copy()
    if alignment.segment is not None and alignment.segment_q_nav_slam_wxyz is not None \
            and len(alignment.segment_q_nav_slam_wxyz):
        seg = alignment.segment
        q_ns = alignment.segment_q_nav_slam_wxyz[np.clip(seg, 0, None)]
        valid &= seg >= 0
    else:
        q_ns = np.broadcast_to(alignment.q_nav_slam_wxyz, (n, 4))
    if alignment.outlier is not None:
        valid &= ~alignment.outlier
    q = rot.mul(rot.mul(q_ns, slam.quat_wxyz), rot.conj(q_ic))
    cov = None
    if slam.cov is not None:
        R = rot.to_matrix(q_ic)
        cov = R @ slam.cov @ R.T
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    t = slam.t + alignment.time_offset_s
    return OrientationTrack(t, rot.normalize(q), cov, nav_frame, valid, dict(slam.extras), slam.name or "slam")


# ------------------------------------------------------------------------------------------------
# what a SLAM source is (shared by the fusion methods and the graph)

def _known_q_imu_cam(sequence: Sequence) -> np.ndarray:
    if sequence.camera is not None and sequence.camera.q_imu_cam_wxyz is not None:
        return np.asarray(sequence.camera.q_imu_cam_wxyz, dtype=float)
    for src in (sequence.meta, sequence.meta.get("sim", {})):
        if "q_imu_cam_wxyz" in src:
            return np.asarray(src["q_imu_cam_wxyz"], dtype=float)
    raise ValueError(f"{sequence.name}: camera_to_imu='known' but the sequence provides no "
                     "camera.q_imu_cam_wxyz nor meta['q_imu_cam_wxyz']")


CAMERA_TO_IMU = ("auto", "estimate", "known", "identity")


def resolve_camera_to_imu(sequence: Sequence, camera_to_imu: str):
    """Where the SLAM's camera-to-IMU rotation comes from: ``(q_imu_cam or None, how, fallback)``.

    ``"identity"``: the SLAM's poses are of the IMU body (what VIO systems write); ``"known"``:
    the dataset's calibration (EuRoC ``cam0/sensor.yaml`` T_BS, a Kalibr camchain — the
    sequence's ``camera.q_imu_cam_wxyz`` or ``meta["q_imu_cam_wxyz"]``); ``"estimate"``: hand-eye
    on rotations, falling back to the calibration (or identity) when the motion leaves it
    undetermined; ``"auto"``: by what the SLAM source says (``meta["slam_pose"]``: "body" →
    identity, "camera" → the calibration when there is one), else estimate."""
    if camera_to_imu not in CAMERA_TO_IMU:
        raise ValueError(f"camera_to_imu must be one of {', '.join(CAMERA_TO_IMU)}; got {camera_to_imu!r}")
    pose = sequence.meta.get("slam_pose", "unknown")
    try:
        known = _known_q_imu_cam(sequence)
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
        return _known_q_imu_cam(sequence), "known", None
    fallback = known if (known is not None and pose != "body") else np.array([1.0, 0.0, 0.0, 0.0])
    return None, "estimated", fallback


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
