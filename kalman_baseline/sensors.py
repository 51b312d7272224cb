"""Inclinometer, tilt-compensated compass and sensor characterisation (thesis ch. 2.4, 3.4.2–3.4.4).

The ONE sensor-axis convention of this package (the simulator's and fgfusion's):

* navigation frame NED (x north, y east, z down); body frame FRD (x forward, y right, z down);
* the accelerometer reads **specific force** ``f_b = C_nbᵀ (a_n − g_n)`` with ``g_n = [0, 0, +g]``,
  so a level board at rest reads ``[0, 0, −g]``; any unit (m/s², mG) — only ratios are used;
* the magnetometer reads the field in the body frame, ``m_b = C_nbᵀ m_n`` with
  ``m_n = B [cos I cos D, cos I sin D, sin I]`` (I inclination, positive down; D declination,
  positive east); any unit.

With these axes, at rest ``f_b = g [sin φ, −cos φ sin θ, −cos φ cos θ]`` and

* roll (3.31) ``θ = atan(Ay/Az)``, taken here as ``atan2(−Ay, −Az)`` (the same for |θ| < 90°, and
  right in every quadrant); pitch (3.32) ``φ = atan(Ax / √(Ay² + Az²))`` literally;
* the compass (3.34–3.35) levels the field with ``Ry(φ) Rx(θ)`` of 3.4:
  ``x_h = Hx cos φ + sin φ (Hy sin θ + Hz cos θ)``, ``y_h = Hy cos θ − Hz sin θ``, and
  ``ψ = atan2(−y_h, x_h) + D``. The printed 3.35, ``atan(y_h / (Hx cos φ − sin φ(…)))``, is the
  same formula on the iNEMO's own axes (the thesis flips the pitch matrix's sign and counts yaw
  the other way, fig. 2.6 and the remark under fig. 3.14); in FRD/NED both signs turn.
  ``tests/test_kb_sensors.py`` proves it on a grid of known attitudes with readings built by scipy.

Characterisation (ch. 2.4 and 3.4.4): from a rest recording, the gyro means are its biases and its
σ's the noise (T2.4); Q per 3.38–3.39; R per 3.42 from the statistics of the measured angles (T3.1).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DEG", "G", "inclinometer", "compass", "measure_angles", "process_noise_diag",
    "measurement_noise_diag", "allan_deviation", "bias_walk_bound", "characterise_rest",
    "THESIS_GYRO_MEAN_DEG_S", "THESIS_GYRO_SIGMA_DEG_S", "THESIS_ANGLE_MEAN_DEG",
    "THESIS_ANGLE_SIGMA_DEG", "THESIS_Q_DIAG", "THESIS_R_DIAG",
]

DEG = np.pi / 180.0  # the thesis's k
G = 9.80665

# the thesis's own statistics: T2.4 (gyro at rest, °/s) and T3.1 (measured angles at rest, °)
THESIS_GYRO_MEAN_DEG_S = (0.0930, -3.9590, 4.8400)
THESIS_GYRO_SIGMA_DEG_S = (0.3006, 0.6319, 0.4386)
THESIS_ANGLE_MEAN_DEG = (0.8195, -1.4735, -120.1920)
THESIS_ANGLE_SIGMA_DEG = (0.0640, 0.0770, 1.3385)
# and the matrices it printed: Q (3.39, bias (°/s)², quaternion rad²) and R (3.42, rad²)
THESIS_Q_DIAG = (0.0904, 0.3993, 0.1924, 1.6236e-5, 1.6236e-5, 1.6236e-5, 1.6236e-5)
THESIS_R_DIAG = (1.2461e-6, 1.8057e-6, 5.4578e-4)


def inclinometer(acc) -> tuple[np.ndarray, np.ndarray]:
    """(roll θ, pitch φ) in rad from specific force (3.31–3.32); valid when gravity is the only
    acceleration. ``acc`` (..., 3), any unit."""
    roll, pitch, _ = _inclinometer(np.asarray(acc, dtype=float))
    return roll, pitch


def _inclinometer(a: np.ndarray):
    """(roll, pitch, √(ay² + az²)) of (3.31–3.32)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    h = np.hypot(ay, az)
    return np.arctan2(-ay, -az), np.arctan(ax / np.maximum(h, 1e-300)), h


def compass(mag, roll, pitch, declination_rad: float = 0.0) -> np.ndarray:
    """Tilt-compensated yaw ψ (rad, wrapped to (−π, π]) of (3.34–3.35) in FRD/NED (module doc).

    ``declination_rad`` (D, east positive) turns magnetic into true heading; the thesis used none."""
    return _compass(np.asarray(mag, dtype=float), np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch),
                    declination_rad)


def _compass(m: np.ndarray, sr, cr, sp, cp, declination_rad: float) -> np.ndarray:
    """:func:`compass` from the sines and cosines of roll and pitch."""
    hx, hy, hz = m[..., 0], m[..., 1], m[..., 2]
    xh = hx * cp + sp * (hy * sr + hz * cr)
    yh = hy * cr - hz * sr
    yaw = np.arctan2(-yh, xh) + declination_rad
    # -((-yaw + π) mod 2π − π), the modulo only where it changes something (the same numbers)
    b = -yaw + np.pi
    out = (b < 0.0) | (b >= 2.0 * np.pi)
    if out.any():
        b[out] = b[out] % (2.0 * np.pi)
    return -(b - np.pi)


def measure_angles(acc, mag=None, declination_rad: float = 0.0) -> np.ndarray:
    """(..., 3) the EKF's measurement z = [θ, φ, ψ] (rad); ψ is NaN without a magnetometer."""
    a = np.asarray(acc, dtype=float)
    roll, pitch, h = _inclinometer(a)
    if mag is None:
        yaw = np.full_like(roll, np.nan)
    else:
        # the compass's sines and cosines of roll and pitch from the specific force itself
        # (3.31–3.32: sin θ = −ay/h, cos θ = −az/h, tan φ = ax/h with h = √(ay² + az²)), not by
        # trigonometry of the angles: the same numbers to rounding, four transcendental calls fewer
        # per sample. h = 0 (no tilt information) keeps the trigonometry.
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.hypot(h, a[..., 0])
            sr, cr, sp, cp = -a[..., 1] / h, -a[..., 2] / h, a[..., 0] / r, h / r
        flat = h == 0.0
        if flat.any():
            sr[flat], cr[flat] = np.sin(roll[flat]), np.cos(roll[flat])
            sp[flat], cp[flat] = np.sin(pitch[flat]), np.cos(pitch[flat])
        yaw = _compass(np.asarray(mag, dtype=float), sr, cr, sp, cp, declination_rad)
    return np.stack([roll, pitch, yaw], axis=-1)


def process_noise_diag(gyro_sigma_deg_s, round_decimals: int | None = None) -> np.ndarray:
    """Diagonal of Q (3.38–3.39): ``[σ²wx, σ²wy, σ²wz, σ²g k², …×4]``; bias terms (°/s)², the
    quaternion terms rad² (σ²g converted with k = π/180), ``1/σ²g = Σ 1/σ²wi`` (3.38).

    ``round_decimals=4`` reproduces the thesis's arithmetic exactly: it rounded each variance to
    4 decimals in (°/s)² (0.0904, 0.3993, 0.1924, giving its printed Σ = 18.7638 (s/°)²) and
    σ²g = 1/18.7638 = 0.05329… to 0.0533 (°/s)² before converting: 0.0533·k² = 1.6236e−5 rad².
    Unrounded, T2.4's σ's give 1.6229e−5."""
    s = np.asarray(gyro_sigma_deg_s, dtype=float)
    var = s**2
    if round_decimals is not None:
        var = np.round(var, round_decimals)
    var_g = 1.0 / np.sum(1.0 / var)
    if round_decimals is not None:
        var_g = np.round(var_g, round_decimals)
    return np.concatenate([var, np.full(4, var_g * DEG**2)])


def measurement_noise_diag(angle_sigma_deg) -> np.ndarray:
    """Diagonal of R (3.42): the variances of the measured angles at rest, converted to rad²."""
    return (np.asarray(angle_sigma_deg, dtype=float) * DEG) ** 2


def allan_deviation(x, dt: float, m: int) -> np.ndarray:
    """Overlapping Allan deviation of rate samples ``x`` (N, k) at cluster size ``m`` (τ = mΔt)."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    if not 1 <= m <= (n - 1) // 2:
        raise ValueError(f"allan_deviation: cluster size m={m} needs 1 <= m <= {(n - 1) // 2} for {n} samples")
    theta = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)]) * dt
    d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
    tau = m * dt
    return np.sqrt(np.sum(d**2, axis=0) / (2.0 * tau**2 * (n + 1 - 2 * m)))


def bias_walk_bound(gyr_deg_s, dt: float) -> np.ndarray:
    """The largest bias random walk K (°/s/√s, per axis) a rest recording cannot rule out.

    A rate random walk K shows in the Allan deviation as ``K √(τ/3)``; at the longest usable
    cluster time τ = T/3 the measured deviation (which white noise alone already fills) bounds it:
    ``K ≤ σ_A(τ) √(3/τ)``. For 20 s at 50 Hz with T2.4's noise this is ≈ 0.02 °/s/√s, i.e. a
    per-step variance ≈ 1e−5 (°/s)², four orders of magnitude below the thesis's Q (0.09…0.40)."""
    x = np.asarray(gyr_deg_s, dtype=float)
    m = max(1, (x.shape[0] - 1) // 3)
    m = min(m, (x.shape[0] - 1) // 2)
    tau = m * dt
    return allan_deviation(x, dt, m) * np.sqrt(3.0 / tau)


def _circular_stats(a: np.ndarray) -> tuple[float, float]:
    """Mean and σ of angles about their circular mean (roll or yaw near ±180° must not split)."""
    c = np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a)))
    d = -((-(a - c) + np.pi) % (2 * np.pi) - np.pi)
    m = c + d.mean()
    return float(-((-m + np.pi) % (2 * np.pi) - np.pi)), float(d.std())


def characterise_rest(gyr_deg_s, acc, mag=None, dt: float | None = None, *, acc_offset: str = "level",
                      g: float = 1000.0, declination_rad: float = 0.0) -> dict:
    """Statistics of a rest recording, in the thesis's units, and the Q, R they give.

    ``gyr_deg_s`` (N, 3) °/s; ``acc`` (N, 3) specific force in the unit of ``g`` (mG by default:
    ``g=1000``); ``mag`` (N, 3) any unit or None; ``dt`` (s) for the bias-walk bound.
    ``acc_offset="level"`` takes the board as level at rest (the thesis's T2.5 set-up), so the
    offset is ``mean − [0, 0, −g]`` (``+g`` for a body whose z points up); ``"none"`` assumes no offset (a tilt and an offset are
    indistinguishable at rest, so on a board of unknown tilt no offset can be identified).
    The angles (T3.1) are measured after subtracting the offset.

    Returns a dict of plain lists: ``gyro_bias_deg_s``, ``gyro_sigma_deg_s``, ``acc_offset``,
    ``acc_sigma``, ``mag_mean``, ``mag_sigma``, ``angle_mean_deg``, ``angle_sigma_deg``,
    ``Q_diag`` (7), ``R_diag`` (3; yaw's NaN without a magnetometer), ``bias_walk_deg_s_sqrt_s``.
    """
    gyr = np.asarray(gyr_deg_s, dtype=float)
    acc = np.asarray(acc, dtype=float)
    for name, a in (("gyr", gyr), ("acc", acc)):
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"characterise_rest: {name} must be (N, 3), got {a.shape}")
        if a.shape[0] < 10:
            raise ValueError(f"characterise_rest: {name} has {a.shape[0]} samples; need at least 10 at rest")
    if acc.shape[0] != gyr.shape[0]:
        raise ValueError(f"characterise_rest: acc has {acc.shape[0]} rows, gyr {gyr.shape[0]}")
    if acc_offset == "level":
        # level: gravity along the body's ±z (FRD at rest reads [0, 0, −g]; a z-up body [0, 0, +g])
        mean = acc.mean(axis=0)
        offset = mean - np.array([0.0, 0.0, -g if mean[2] <= 0 else g])
    elif acc_offset == "none":
        offset = np.zeros(3)
    else:
        raise ValueError(f"characterise_rest: acc_offset must be 'level' or 'none', got {acc_offset!r}")
    z = measure_angles(acc - offset, mag, declination_rad)
    roll_mean, roll_sigma = _circular_stats(z[:, 0])
    if mag is not None:
        yaw_mean, yaw_sigma = _circular_stats(z[:, 2])
    else:
        yaw_mean = yaw_sigma = np.nan
    ang_mean = np.array([roll_mean, z[:, 1].mean(), yaw_mean]) / DEG
    ang_sigma = np.array([roll_sigma, z[:, 1].std(), yaw_sigma]) / DEG
    gyro_sigma = gyr.std(axis=0)
    out = {
        "gyro_bias_deg_s": gyr.mean(axis=0).tolist(),
        "gyro_sigma_deg_s": gyro_sigma.tolist(),
        "acc_offset": offset.tolist(),
        "acc_sigma": acc.std(axis=0).tolist(),
        "mag_mean": None if mag is None else np.mean(mag, axis=0).tolist(),
        "mag_sigma": None if mag is None else np.std(mag, axis=0).tolist(),
        "angle_mean_deg": ang_mean.tolist(),
        "angle_sigma_deg": ang_sigma.tolist(),
        "Q_diag": process_noise_diag(gyro_sigma).tolist(),
        "R_diag": measurement_noise_diag(ang_sigma).tolist(),
        "samples": int(gyr.shape[0]),
    }
    if dt is not None and gyr.shape[0] >= 7:
        out["bias_walk_deg_s_sqrt_s"] = bias_walk_bound(gyr, dt).tolist()
        out["dt_s"] = float(dt)
    return out
