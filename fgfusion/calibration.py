"""Sensor characterisation from a rest recording (thesis ch. 2.4 and 3.4.4).

The statistics of a rest (gyro biases and σ's as in T2.4, accelerometer offsets as in T2.5, the
measured angles' statistics as in T3.1) give the AHRS EKF's Q (3.38–3.39) and R (3.42). The
numbers are computed by :func:`kalman_baseline.sensors.characterise_rest` in the thesis's units
(°/s, mG, rad²); this module adds the SI values, reads rest recordings (a dataset spec or a CSV
file), detects the initial rest, and saves/loads the JSON file that method ``ahrs-ekf`` accepts
(``calibration=FILE``). The ``fgfusion calibrate`` subcommand is :mod:`fgfusion.calibrate_cli`.

CSV input: a header line, then ``t,gx,gy,gz,ax,ay,az[,mx,my,mz]`` in s, rad/s, m/s² (specific
force) and µT, in the body frame FRD of a board whose navigation frame is NED (the thesis's).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from kalman_baseline import sensors

from .rest import detect_rest, rest_samples  # noqa: F401  (public here too)
from .sequence_setup import G  # the one gravity constant
from .types import ImuData, Sequence

__all__ = ["G", "MG", "characterise_imu", "characterise_sequence", "detect_rest", "rest_samples",
           "read_csv", "save", "load", "FORMAT"]

log = logging.getLogger(__name__)

MG = G * 1e-3  # m/s² per mG
FORMAT = "fgfusion-calibration-1"
_REQUIRED = ("gyro_bias_deg_s", "gyro_sigma_deg_s", "acc_offset_m_s2", "Q_diag", "R_diag")


def characterise_imu(imu: ImuData, rest_s: float | None = None, *, acc_offset: str = "level",
                     declination_deg: float = 0.0, source: str = "") -> dict:
    """Characterise the first ``rest_s`` seconds (detected when None) of a recording.

    Returns the thesis-unit statistics of :func:`kalman_baseline.sensors.characterise_rest` plus
    SI values: ``gyro_bias_rad_s``, ``gyro_sigma_rad_s``, ``acc_offset_m_s2``, ``acc_sigma_m_s2``,
    and ``rest_s``, ``rate_hz``, ``source``, ``format``."""
    if rest_s is None:
        rest_s = detect_rest(imu)
        log.info("calibration: detected an initial rest of %.2f s", rest_s)
    if rest_s <= 0:
        raise ValueError(f"rest_s: must be positive, got {rest_s!r}")
    n = rest_samples(imu, rest_s)
    dt = float(np.median(np.diff(imu.t[:n])))
    mag = None if imu.mag is None else imu.mag[:n]
    ch = sensors.characterise_rest(np.degrees(imu.gyr[:n]), imu.acc[:n] / MG, mag, dt,
                                   acc_offset=acc_offset, g=1000.0,
                                   declination_rad=np.radians(declination_deg))
    ch.update({
        "format": FORMAT,
        "source": source,
        "rest_s": float(imu.t[n - 1] - imu.t[0]),
        "rate_hz": 1.0 / dt,
        "acc_offset_mode": acc_offset,
        "declination_deg": float(declination_deg),
        "gyro_bias_rad_s": np.radians(ch["gyro_bias_deg_s"]).tolist(),
        "gyro_sigma_rad_s": np.radians(ch["gyro_sigma_deg_s"]).tolist(),
        "acc_offset_m_s2": (np.array(ch["acc_offset"]) * MG).tolist(),
        "acc_sigma_m_s2": (np.array(ch["acc_sigma"]) * MG).tolist(),
        "units": {"gyro_*_deg_s": "deg/s", "acc_offset": "mG", "acc_sigma": "mG", "Q_diag":
                  "bias (deg/s)^2 x3, quaternion rad^2 x4 (per step)", "R_diag": "rad^2",
                  "angle_*_deg": "deg", "mag_*": "input unit (uT)",
                  "bias_walk_deg_s_sqrt_s": "deg/s/sqrt(s)"},
    })
    return ch


def characterise_sequence(seq: Sequence, rest_s: float | None = None, **options) -> dict:
    """:func:`characterise_imu` on a sequence; ``rest_s`` defaults to ``seq.meta["rest_s"]`` or the
    detected rest."""
    if rest_s is None:
        rest_s = seq.meta.get("rest_s")
    return characterise_imu(seq.imu, rest_s, source=seq.name, **options)


def read_csv(path: str | Path) -> ImuData:
    """Read ``t,gx,gy,gz,ax,ay,az[,mx,my,mz]`` (SI, one header line)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: not a numeric CSV with one header line "
                         f"(t,gx,gy,gz,ax,ay,az[,mx,my,mz]): {exc}") from None
    if data.shape[1] not in (7, 10):
        raise ValueError(f"{path}: expected 7 or 10 columns (t,gx,gy,gz,ax,ay,az[,mx,my,mz]), "
                         f"got {data.shape[1]}")
    if data.shape[0] < 10:
        raise ValueError(f"{path}: {data.shape[0]} data rows; need at least 10")
    mag = data[:, 7:10] if data.shape[1] == 10 else None
    return ImuData(data[:, 0], data[:, 1:4], data[:, 4:7], mag, frame="FRD")


def save(cal: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(cal, indent=2, allow_nan=True) + "\n")


def load(path: str | Path) -> dict:
    """Read a calibration file; a missing file or field raises with the name of what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration {path}: no such file")
    try:
        cal = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"calibration {path}: not JSON ({exc})") from None
    if not isinstance(cal, dict):
        raise ValueError(f"calibration {path}: expected a JSON object")
    missing = [k for k in _REQUIRED if k not in cal]
    if missing:
        raise ValueError(f"calibration {path}: missing field(s) {', '.join(missing)} "
                         f"(write it with `fgfusion calibrate`)")
    for key, n in (("gyro_bias_deg_s", 3), ("gyro_sigma_deg_s", 3), ("acc_offset_m_s2", 3),
                   ("Q_diag", 7), ("R_diag", 3)):
        arr = np.asarray(cal[key], dtype=float)
        if arr.shape != (n,):
            raise ValueError(f"calibration {path}: {key} must have {n} numbers, got shape {arr.shape}")
        finite = np.isfinite(arr)
        if key == "R_diag":
            finite[2] = True  # NaN yaw variance: no magnetometer at calibration time
        if not finite.all():
            raise ValueError(f"calibration {path}: {key} has a non-finite entry at index "
                             f"{int(np.flatnonzero(~finite)[0])}")
    return cal
