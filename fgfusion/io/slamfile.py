"""Dataset kind ``slamfile:SLAM.txt:truth=GT.txt``: a real SLAM's trajectory file as the SLAM
stream, its dataset's ground truth as the truth, and an IMU synthesised from the truth with the
thesis's sensor noise (the card: ``datasets/tum_fr2_desk.md``).

Frames and what is assumed (TUM RGB-D's conventions; other datasets: pass the options):

* the ground truth is the **camera's optical frame** (x right, y down, z forward) in the motion-
  capture world; that world is taken as **z up** (``world_up="z"``: TUM's mocap frame; in
  fr2/desk the camera's down axis has a mean world z of −0.81 and the camera is 1.2–1.8 m high)
  with an arbitrary horizontal x. Navigation = NED with x along the world's y and y along its x
  (``q_NED_world = [0, 1/√2, 1/√2, 0]``, the ENU→NED turn applied to a z-up frame);
* the IMU body = FRD, rigidly attached with the fixed, known ``q_imu_cam`` (camera z = body x,
  camera x = body y, camera y = body z; :func:`fgfusion.sim.thesis.nominal_q_imu_cam`), so
  ``q_nb = q_NED_world ⊗ q_world_cam ⊗ q_imu_cam⁻¹``; the value is in ``meta["q_imu_cam_wxyz"]``
  (the fusion estimates it unless told ``camera_to_imu="known"``);
* truth = the ground-truth orientation, smoothed (Gaussian, σ ``smooth_s`` = 20 ms, per gap-free
  segment; the motion capture's own jitter would otherwise become gyro noise of ~20 °/s) and
  resampled to ``rate_hz``; samples farther than ``max_gap_s`` from any ground-truth sample
  (the capture's dropouts, up to 12 s in fr2/desk) are interpolated and marked invalid;
* gyro = the mean body rate over each interval of the truth (as ``sim:thesis``) + the thesis's
  bias (T2.4 mean + a per-seed offset, slow walk) and white noise; accelerometer = specific force
  ``C_nbᵀ (a_n − g_n)`` with ``a_n`` from the smoothed positions (σ ``acc_smooth_s`` = 0.1 s;
  ``accel="gravity"`` leaves it out) + T2.5 offset and noise; magnetometer = the thesis site's
  field (Puebla: 41 µT, inclination 46.5°, declination 4.5°, ``meta["mag_declination_deg"]``) +
  T2.6 noise. Noise values: :mod:`fgfusion.sim.thesis` (the same constants);
* ``prepend_rest_s`` (20 s by default) of synthetic rest at the first pose before the recording,
  as the thesis's procedure starts (characterisation, bias convergence); its truth is that pose;
  the SLAM has no samples there. ``prepend_rest_s=0`` drops it (the AHRS then falls back to the
  thesis's printed Q and R).

The SLAM file is read with :func:`fgfusion.io.trajectory.read_trajectory` (TUM, OpenVINS with
covariance, EuRoC csv, KITTI) into ``sequence.slam`` (frame ``"slam"``, the camera in the SLAM's
world; its covariance if the format has one).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

from .. import rotations as rot
from ..types import ImuData, OrientationTrack, Sequence
from .trajectory import read_trajectory

log = logging.getLogger(__name__)

__all__ = ["load", "Q_NED_FROM_ZUP"]

Q_NED_FROM_ZUP = rot.Q_NED_FROM_ENU


def _segments(t: np.ndarray, max_gap_s: float) -> list[slice]:
    cut = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    edges = np.concatenate([[0], cut, [len(t)]])
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def _smooth_quats(t: np.ndarray, q: np.ndarray, sigma_s: float, max_gap_s: float) -> np.ndarray:
    """Gaussian smoothing of sign-continuous quaternion components, per gap-free segment."""
    q = q.copy()
    # sign continuity (q and −q are the same rotation)
    flip = np.sum(q[1:] * q[:-1], axis=1) < 0
    sign = np.cumprod(np.where(np.concatenate([[False], flip]), -1.0, 1.0))
    q *= sign[:, None]
    out = q.copy()
    dt = float(np.median(np.diff(t)))
    s = sigma_s / dt
    for seg in _segments(t, max_gap_s):
        if seg.stop - seg.start > 3 and s > 0:
            out[seg] = gaussian_filter1d(q[seg], s, axis=0, mode="nearest")
    return rot.normalize(out)


def _smooth(t: np.ndarray, x: np.ndarray, sigma_s: float, max_gap_s: float) -> np.ndarray:
    out = x.copy()
    dt = float(np.median(np.diff(t)))
    for seg in _segments(t, max_gap_s):
        if seg.stop - seg.start > 3:
            out[seg] = gaussian_filter1d(x[seg], sigma_s / dt, axis=0, mode="nearest")
    return out


def load(path, *, truth, seed: int = 0, rate_hz: float = 50.0, prepend_rest_s: float = 20.0,
         accel: str = "positions", smooth_s: float = 0.02, acc_smooth_s: float = 0.1,
         max_gap_s: float = 0.05, world_up: str = "z", slam_format: str = "auto",
         truth_format: str = "auto", name: str | None = None) -> list[Sequence]:
    """One Sequence from a SLAM trajectory file and its ground truth (module doc)."""
    from ..sim import thesis as th

    if accel not in ("positions", "gravity"):
        raise ValueError(f"slamfile: accel must be 'positions' or 'gravity', got {accel!r}")
    if world_up != "z":
        raise ValueError(f"slamfile: world_up={world_up!r} not supported (only a z-up ground-truth world)")
    if rate_hz <= 0:
        raise ValueError(f"slamfile: rate_hz must be positive, got {rate_hz!r}")
    slam_path, gt_path = Path(path), Path(truth)
    if not gt_path.is_absolute() and not gt_path.exists() and (slam_path.parent / gt_path).exists():
        gt_path = slam_path.parent / gt_path  # truth= relative to the SLAM file's folder
    gt = read_trajectory(gt_path, truth_format, frame="world", on_duplicate="drop")
    slam = read_trajectory(slam_path, slam_format, frame="slam", on_duplicate="drop", name="slam")
    rng = np.random.default_rng(seed)
    sc = th.ThesisScenario(seed=seed, rate_hz=rate_hz, rest_s=prepend_rest_s)

    # the truth on the IMU time line (the SLAM's span within the ground truth's)
    t_start_motion = max(gt.t[0], slam.t[0]) if prepend_rest_s > 0 else gt.t[0]
    t_end = min(gt.t[-1], slam.t[-1])
    dt = 1.0 / rate_hz
    t_mot = np.arange(t_start_motion, t_end, dt)
    q_gt = _smooth_quats(gt.t, gt.quat_wxyz, smooth_s, max_gap_s * 4)
    r_gt = Rotation.from_quat(rot.wxyz_to_xyzw(q_gt))
    q_wc = rot.xyzw_to_wxyz(Slerp(gt.t, r_gt)(t_mot).as_quat())
    near = np.abs(gt.t[np.clip(np.searchsorted(gt.t, t_mot), 0, len(gt) - 1)] - t_mot)
    near = np.minimum(near, np.abs(gt.t[np.clip(np.searchsorted(gt.t, t_mot) - 1, 0, len(gt) - 1)] - t_mot))
    valid_mot = near <= max_gap_s
    pos = gt.extras.get("position")
    a_mot = np.zeros((len(t_mot), 3))
    if pos is not None and accel == "positions":
        # acceleration per gap-free segment of the capture (differentiating across a dropout would
        # turn the interpolation's kinks into spikes), zero in the dropouts
        for seg in _segments(gt.t, max_gap_s * 4):
            ts = gt.t[seg]
            if len(ts) < 10 or ts[-1] - ts[0] < 4 * acc_smooth_s:
                continue
            # on a uniform 100 Hz grid (the capture's stamps are irregular, some nearly repeated)
            h = 0.01
            tu = np.arange(ts[0], ts[-1], h)
            pu = np.stack([np.interp(tu, ts, pos[seg][:, i]) for i in range(3)], axis=1)
            pu = gaussian_filter1d(pu, acc_smooth_s / h, axis=0, mode="nearest")
            au = np.gradient(np.gradient(pu, h, axis=0), h, axis=0)
            inside = (t_mot >= ts[0] + 3 * acc_smooth_s) & (t_mot <= ts[-1] - 3 * acc_smooth_s)
            for i in range(3):
                a_mot[inside, i] = np.interp(t_mot[inside], tu, au[:, i])

    n_rest = int(round(prepend_rest_s * rate_hz)) if prepend_rest_s > 0 else 0
    t_rest = t_start_motion - dt * np.arange(n_rest, 0, -1)
    t = np.concatenate([t_rest, t_mot])
    q_wc = np.vstack([np.repeat(q_wc[:1], n_rest, axis=0), q_wc])
    a_w = np.vstack([np.zeros((n_rest, 3)), a_mot])
    valid = np.concatenate([np.ones(n_rest, bool), valid_mot])
    if len(t) < 10:
        raise ValueError(f"slamfile: the SLAM ({slam.t[0]:.3f}–{slam.t[-1]:.3f} s) and the ground truth "
                         f"({gt.t[0]:.3f}–{gt.t[-1]:.3f} s) overlap in {len(t_mot)} IMU samples")

    q_ic = th.nominal_q_imu_cam()
    q_nb = rot.normalize(rot.mul(rot.mul(Q_NED_FROM_ZUP, q_wc), rot.conj(q_ic)))
    n = len(t)

    # gyro (2.2): the mean body rate over each interval + bias + noise (as sim:thesis)
    w_true = np.vstack([rot.log(rot.mul(rot.conj(q_nb[:-1]), q_nb[1:])) / np.diff(t)[:, None],
                        np.zeros((1, 3))])
    bias0 = (np.array(sc.gyro_bias_mean_deg_s) + rng.normal(0, sc.gyro_bias_spread_deg_s, 3)) * th.DEG
    walk = np.cumsum(rng.normal(0, sc.gyro_bias_walk_deg_s_per_sqrt_s * th.DEG * np.sqrt(dt), (n, 3)), axis=0)
    bias = bias0 + walk - walk.mean(axis=0)
    gyr = w_true + bias + rng.normal(0, 1, (n, 3)) * np.array(sc.gyro_sigma_deg_s) * th.DEG

    # accelerometer (2.1): specific force from the positions' second derivative (NED)
    g_n = np.array([0.0, 0.0, th.G])
    a_n = rot.rotate(np.broadcast_to(Q_NED_FROM_ZUP, (n, 4)), a_w)
    acc_offset = np.array(sc.acc_offset_mg) * th.MG
    acc = (rot.rotate(rot.conj(q_nb), a_n - g_n) + acc_offset
           + rng.normal(0, 1, (n, 3)) * np.array(sc.acc_sigma_mg) * th.MG)

    # magnetometer (2.3): the thesis site's field + noise (1 mgauss = 0.1 µT)
    m_n = th.field_nav_uT(sc)
    mag = (rot.rotate(rot.conj(q_nb), np.broadcast_to(m_n, (n, 3)))
           + rng.normal(0, 1, (n, 3)) * np.array(sc.mag_sigma_mgauss) * 0.1)

    imu = ImuData(t, gyr, acc, mag, frame="FRD", mag_unit="uT")
    truth_track = OrientationTrack(t, q_nb, frame="NED", valid=valid, name="truth")
    a_norm = np.linalg.norm(a_n, axis=1)
    meta = {
        "sensor": "IMU synthesised from the ground truth with the thesis's iNEMO noise (T2.4-T2.6)",
        "rate_hz": rate_hz,
        "units": {"gyr": "rad/s", "acc": "m/s^2", "mag": "uT"},
        "licence": "SLAM estimate and ground truth: see the dataset card (TUM RGB-D: CC BY 4.0)",
        "rest_s": float(prepend_rest_s) if n_rest else None,
        "rest_level": False,
        "rest_calibration": bool(n_rest),  # the synthetic iNEMO board's rest, characterised as the thesis does
        "body_frame": "FRD",
        "q_imu_cam_wxyz": q_ic,
        "mag_declination_deg": sc.field_declination_deg,
        "slam_file": str(slam_path),
        "truth_file": str(gt_path),
        "acc_from_positions_max_m_s2": float(a_norm.max()) if accel == "positions" else 0.0,
        "sim": {"gyro_bias_rad_s": bias0, "gyro_bias_series_rad_s": bias, "acc_offset_m_s2": acc_offset,
                "mag_field_nav_uT": m_n, "q_imu_cam_wxyz": q_ic},
    }
    if meta["rest_s"] is None:
        del meta["rest_s"]
    log.info("slamfile: %s + %s: %d IMU samples at %g Hz (%d s synthetic rest), %d SLAM samples, "
             "%.1f %% of the truth invalid (capture gaps)", slam_path.name, gt_path.name, n, rate_hz,
             int(prepend_rest_s), len(slam), 100.0 * (~valid).mean())
    seq = Sequence(imu=imu, name=name or f"slamfile:{slam_path.stem}", nav_frame="NED", slam=slam,
                   truth=truth_track, meta=meta)
    return [seq]
