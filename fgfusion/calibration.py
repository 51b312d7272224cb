"""Sensor characterisation from a rest recording (thesis ch. 2.4 and 3.4.4) and ``fgfusion calibrate``.

The statistics of a rest (gyro biases and σ's as in T2.4, accelerometer offsets as in T2.5, the
measured angles' statistics as in T3.1) give the AHRS EKF's Q (3.38–3.39) and R (3.42). The
numbers are computed by :func:`kalman_baseline.sensors.characterise_rest` in the thesis's units
(°/s, mG, rad²); this module adds the SI values, reads rest recordings (a dataset spec or a CSV
file), detects the initial rest, and saves/loads the JSON file that method ``ahrs-ekf`` accepts
(``calibration=FILE``).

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
           "read_csv", "save", "load", "register", "FORMAT"]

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


# -- the `calibrate` subcommand -------------------------------------------------------------
def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="characterise a rest recording: biases, sigmas, the EKF's Q and R",
        description="Characterise the initial rest of a recording (thesis T2.4-2.6, 3.1): gyro "
                    "biases and noise, accelerometer offset, the measured angles' statistics, and "
                    "the AHRS EKF's Q (3.38) and R (3.42). Writes a JSON file that method "
                    "ahrs-ekf accepts (calibration=FILE or --calibration FILE).")
    p.add_argument("source", metavar="SOURCE",
                   help="a dataset spec (e.g. sim:rest, sim:thesis:seed=1) or a CSV file "
                        "t,gx,gy,gz,ax,ay,az[,mx,my,mz] (SI, FRD body, one header line)")
    p.add_argument("--rest-seconds", type=float, default=None, metavar="S",
                   help="length of the rest at the start (default: the dataset's, or detected)")
    p.add_argument("--out", metavar="FILE", help="write the calibration JSON here")
    p.add_argument("--acc-offset", choices=["level", "none"], default="level",
                   help="level: the board lay level at rest, so mean - [0,0,-g] is the offset "
                        "(the thesis's T2.5 set-up); none: no offset (default: level)")
    p.add_argument("--declination-deg", type=float, default=0.0,
                   help="magnetic declination (east positive) for the yaw statistics")
    m = p.add_argument_group("magnetometer (--mag): hard and soft iron, docs/magnetometer.md")
    m.add_argument("--mag", action="store_true",
                   help="calibrate the magnetometer (hard iron b, soft iron S: m_meas = S m_true + b) from the "
                        "whole recording (a rest is not needed); --out writes the file --mag-calib / "
                        "mag_calib= apply")
    m.add_argument("--mag-method", choices=["attitude", "ellipsoid"], default="attitude",
                   help="attitude: with the gyro+accelerometer attitude (the IMU-only factor graph), "
                        "ellipsoid: the field samples alone (default: attitude)")
    m.add_argument("--field-uT", type=float, default=None, metavar="UT",
                   help="the local field's magnitude (e.g. from a geomagnetic model); fixes S's overall "
                        "scale, which the data cannot tell (default: none, the scale is named unobserved)")
    m.add_argument("--span", metavar="START:END", default=None,
                   help="use this part of the recording: seconds from the start or percentages, e.g. "
                        "0:50%% (the first half), 30:120")
    p.set_defaults(func=cmd_calibrate)


def source_sequence(source: str, command: str = "calibrate") -> Sequence:
    """The one sequence a ``calibrate`` SOURCE names: a dataset spec (its first sequence, warned
    when there are more) or a CSV file (module doc; navigation frame NED)."""
    from . import datasets
    kind = source.partition(":")[0]
    if ":" in source and kind in datasets.KINDS:
        seqs = datasets.load(source)
        if not seqs:
            raise ValueError(f"{source}: no sequence")
        if len(seqs) > 1:
            log.warning("%s: %s has %d sequences; using the first (%s)", command, source, len(seqs),
                        seqs[0].name)
        return seqs[0]
    return Sequence(read_csv(source), name=str(source), nav_frame="NED")


def _source_imu(source: str) -> tuple[ImuData, str, float | None]:
    seq = source_sequence(source)
    return seq.imu, seq.name, seq.meta.get("rest_s")


def cmd_calibrate(args) -> int:
    if args.mag:
        from .magcal import cmd_calibrate_mag
        return cmd_calibrate_mag(args)
    imu, name, meta_rest = _source_imu(args.source)
    rest = args.rest_seconds if args.rest_seconds is not None else meta_rest
    cal = characterise_imu(imu, rest, acc_offset=args.acc_offset, declination_deg=args.declination_deg,
                           source=name)
    q, r = cal["Q_diag"], cal["R_diag"]
    print(f"source: {name}  rest: {cal['rest_s']:.2f} s  ({cal['samples']} samples at {cal['rate_hz']:.1f} Hz)")
    print("gyro bias  (deg/s): " + "  ".join(f"{v:+.4f}" for v in cal["gyro_bias_deg_s"]))
    print("gyro sigma (deg/s): " + "  ".join(f"{v:.4f}" for v in cal["gyro_sigma_deg_s"]))
    print("acc offset (mG):    " + "  ".join(f"{v:+.3f}" for v in cal["acc_offset"]))
    print("angles mean (deg):  " + "  ".join(f"{v:+.4f}" for v in cal["angle_mean_deg"]))
    print("angles sigma (deg): " + "  ".join(f"{v:.4f}" for v in cal["angle_sigma_deg"]))
    print("Q = diag(" + ", ".join(f"{v:.4g}" for v in q) + ")   [bias (deg/s)^2 x3, quaternion rad^2 x4]")
    print("R = diag(" + ", ".join(f"{v:.4e}" for v in r) + ")   [rad^2]")
    if "bias_walk_deg_s_sqrt_s" in cal:
        print("bias random walk bound (deg/s/sqrt(s)): "
              + "  ".join(f"{v:.4f}" for v in cal["bias_walk_deg_s_sqrt_s"]))
    if args.out:
        save(cal, args.out)
        print(f"wrote {args.out}")
    return 0
