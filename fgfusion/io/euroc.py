"""EuRoC MAV / ASL folder layout: ``mav0/imu0``, ``mav0/cam0``, ``mav0/state_groundtruth_estimate0``.

Frames and units of the sequence produced:

* body frame ``"euroc_imu0"`` — the ADIS16448 IMU frame. EuRoC's body frame B *is* imu0
  (``imu0/sensor.yaml`` ``T_BS`` = identity, checked), and the ground truth
  ``state_groundtruth_estimate0`` gives ``q_RS``/``p_RS_R`` of the body (its ``T_BS`` = identity,
  checked too), so ``truth`` maps imu0 vectors to the world;
* navigation frame ``"ENU"`` — EuRoC's Vicon/Leica world R, which is gravity aligned with z up
  (at rest the truth turns the specific force to +z; checked in the tests) but whose heading is
  arbitrary (not east). The name "ENU" says z-up right-handed, which is what the filters need;
  there is **no magnetometer**, so heading is unobservable for every estimator and only the
  inclination error is meaningful (``meta["heading_observable"] = False``);
* ``imu.gyr`` rad/s, ``imu.acc`` m/s² (specific force), ``t`` s (EuRoC's ns stamps / 1e9);
* ``truth`` at the ground truth's own stamps (200 Hz, starting ≈ 1 s after the IMU), read from
  ``data.csv`` (EuRoC csv, w-first) or a TUM-order ``*.txt`` in that folder (x-first);
  positions in ``truth.extras["position"]``;
* ``camera`` — a :class:`~fgfusion.types.CameraStream` of cam0 (intrinsics ``[fu, fv, cu, cv]``,
  radial-tangential distortion, ``T_BS`` → ``q_imu_cam_wxyz``/``p_imu_cam``), reading the PNGs
  lazily with OpenCV (extra ``camera``); images listed in ``data.csv`` but absent on disk are
  left out and reported (``meta["cam0_missing"]``).

Metadata: ``rest_s`` (initial stillness on the ground, rotors running: 0.5 s moving means of
gyr and acc stay within 0.02 rad/s and 0.15 m/s² of the first 0.5 s; minus 0.25 s),
``rest_mask`` (IMU-length bool), the IMU noise
densities from ``imu0/sensor.yaml`` (``imu_noise``), ``body_frame``, ``nav_frame``,
``heading_observable``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from .. import rotations as rot
from ..types import CameraStream, ImuData, OrientationTrack, Sequence
from . import trajectory

__all__ = ["load", "read_imu_csv", "read_sensor_yaml", "BODY_FRAME", "NAV_FRAME"]

log = logging.getLogger(__name__)

BODY_FRAME = "euroc_imu0"
NAV_FRAME = "ENU"


def _mav0(path: Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"EuRoC path not found: {path} (expected an ASL folder with mav0/)")
    for cand in (path, path / "mav0"):
        if (cand / "imu0").is_dir():
            return cand
    raise ValueError(f"EuRoC {path}: not an ASL layout: expected {path}/mav0/imu0/data.csv "
                     "(or {path}/imu0/data.csv)")


def read_sensor_yaml(path: Path) -> dict:
    """The few keys fgfusion needs from an ASL ``sensor.yaml`` (OpenCV ``%YAML:1.0`` style, which
    plain YAML parsers reject): ``T_BS`` (4, 4), ``rate_hz``, ``resolution``, ``intrinsics``,
    ``distortion_coefficients``, ``camera_model``, ``distortion_model``, the noise densities."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"EuRoC sensor file not found: {path}")
    text = "\n".join(line.split("#", 1)[0] for line in path.read_text(encoding="utf-8").splitlines())
    out: dict = {}
    m = re.search(r"T_BS:\s*(?:\n\s*\w+:\s*\d+\s*)*\n\s*data:\s*\[([^\]]*)\]", text)
    if m:
        vals = [float(v) for v in m.group(1).replace("\n", " ").split(",") if v.strip()]
        if len(vals) != 16:
            raise ValueError(f"{path}: T_BS data has {len(vals)} numbers, expected 16 (4x4)")
        out["T_BS"] = np.array(vals).reshape(4, 4)
    for key in ("intrinsics", "distortion_coefficients", "resolution"):
        mk = re.search(rf"^{key}:\s*\[([^\]]*)\]", text, re.M)
        if mk:
            out[key] = [float(v) for v in mk.group(1).split(",") if v.strip()]
    for key in ("rate_hz", "gyroscope_noise_density", "gyroscope_random_walk",
                "accelerometer_noise_density", "accelerometer_random_walk"):
        mk = re.search(rf"^{key}:\s*([-+0-9.eE]+)", text, re.M)
        if mk:
            out[key] = float(mk.group(1))
    for key in ("camera_model", "distortion_model", "sensor_type"):
        mk = re.search(rf"^{key}:\s*(\S+)", text, re.M)
        if mk:
            out[key] = mk.group(1)
    return out


def _read_csv_rows(path: Path, ncols: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(int64 ns stamps, float rows of the other columns); a short/garbled row raises naming the
    file and line."""
    if not path.is_file():
        raise FileNotFoundError(f"EuRoC {what} file not found: {path}")
    ns: list[int] = []
    rows: list[list[float]] = []
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split(",")
            if len(parts) != ncols:
                raise ValueError(f"{path}:{lineno}: expected {ncols} comma-separated columns ({what}), "
                                 f"got {len(parts)} (truncated file?)")
            try:
                ns.append(int(parts[0]))
                rows.append([float(p) for p in parts[1:]])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a numeric {what} row: {s[:80]!r}") from None
    if not ns:
        raise ValueError(f"{path}: no data rows ({what})")
    return np.asarray(ns, dtype=np.int64), np.asarray(rows, dtype=np.float64)


def _seconds(ns: np.ndarray) -> np.ndarray:
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9


def read_imu_csv(path: Path) -> ImuData:
    """``#timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s²]``."""
    ns, d = _read_csv_rows(Path(path), 7, "imu0: t[ns], gyr xyz, acc xyz")
    return ImuData(_seconds(ns), d[:, 0:3], d[:, 3:6], None, frame=BODY_FRAME)


def _is_identity(T: np.ndarray, tol=1e-9) -> bool:
    return bool(np.allclose(T, np.eye(4), atol=tol))


def _find_groundtruth(mav0: Path, groundtruth) -> Path | None:
    if groundtruth is not None:
        p = Path(groundtruth)
        if not p.is_file():
            raise FileNotFoundError(f"EuRoC ground truth file not found: {p}")
        return p
    d = mav0 / "state_groundtruth_estimate0"
    if not d.is_dir():
        return None
    if (d / "data.csv").is_file():
        return d / "data.csv"
    txt = sorted(d.glob("*.txt"))
    return txt[0] if txt else None


def _rest_duration(imu: ImuData) -> float:
    """End of the initial stillness (s). The rotors vibrate the IMU even on the ground (|gyr|
    scatter ≈ 0.05 rad/s, |acc| ≈ 0.3 m/s²), so 0.5 s moving means are compared with the first
    0.5 s: rest ends where the gyro mean moves by > 0.02 rad/s or the accelerometer mean by
    > 0.15 m/s²; minus a 0.25 s margin."""
    rate = imu.rate_hz
    w = max(2, int(round(0.5 * rate)))
    if len(imu) < 2 * w:
        return 0.0
    k = np.ones(w) / w

    def mov(x):
        return np.stack([np.convolve(x[:, i], k, mode="valid") for i in range(3)], axis=1)

    gm, am = mov(imu.gyr), mov(imu.acc)
    moving = (np.linalg.norm(gm - gm[0], axis=1) > 0.02) | (np.linalg.norm(am - am[0], axis=1) > 0.15)
    if not moving.any():
        return float(imu.t[-1] - imu.t[0])
    end = imu.t[int(np.argmax(moving)) + w // 2]  # window centre
    return max(0.0, float(end - imu.t[0]) - 0.25)


def _camera(mav0: Path, name: str = "cam0") -> tuple[CameraStream | None, dict]:
    d = mav0 / name
    if not (d / "data.csv").is_file():
        return None, {}
    info = read_sensor_yaml(d / "sensor.yaml")
    for key in ("intrinsics", "resolution", "T_BS"):
        if key not in info:
            raise ValueError(f"{d / 'sensor.yaml'}: missing {key} (expected pinhole intrinsics "
                             "[fu, fv, cu, cv], resolution [w, h] and T_BS)")
    if info.get("camera_model", "pinhole") != "pinhole":
        raise ValueError(f"{d / 'sensor.yaml'}: camera_model {info['camera_model']!r}; only pinhole is supported")
    stamps: list[int] = []
    files: list[Path] = []
    missing = 0
    with (d / "data.csv").open("r", encoding="utf-8") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = [p.strip() for p in s.split(",")]
            if len(parts) != 2:
                raise ValueError(f"{d / 'data.csv'}:{lineno}: expected 'timestamp [ns],filename'")
            f = d / "data" / parts[1]
            if not f.is_file():
                missing += 1
                continue
            stamps.append(int(parts[0]))
            files.append(f)
    if missing:
        log.warning("EuRoC %s: %d image(s) listed in data.csv are not on disk; left out", name, missing)
    if not files:
        log.warning("EuRoC %s: no images on disk; no camera stream", name)
        return None, {f"{name}_missing": missing}
    fu, fv, cu, cv = info["intrinsics"][:4]
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    dist = np.asarray(info.get("distortion_coefficients", [0.0] * 4), dtype=float)
    T = info["T_BS"]  # camera (sensor) -> body = imu0
    width, height = (int(v) for v in info["resolution"][:2])

    def frame(i: int, _files=tuple(files)) -> np.ndarray:
        import cv2

        img = cv2.imread(str(_files[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"EuRoC {name}: cannot read image {_files[i]} (expected an 8-bit PNG)")
        if img.shape != (height, width):
            raise ValueError(f"EuRoC {name}: image {_files[i]} is {img.shape[1]}x{img.shape[0]}, "
                             f"sensor.yaml says {width}x{height}")
        return img

    cam = CameraStream(_seconds(np.asarray(stamps, dtype=np.int64)), frame, K, width, height, dist=dist,
                       q_imu_cam_wxyz=rot.from_matrix(T[:3, :3]), p_imu_cam=T[:3, 3].copy(), name=name)
    return cam, {f"{name}_missing": missing, f"{name}_files": [str(f) for f in files]}


def _rest_tilt(imu: ImuData, truth: OrientationTrack, rest_mask: np.ndarray):
    """During the initial rest: the body-frame up direction per the accelerometer (mean specific
    force) and per the truth, and the angle between them (deg). None when they do not overlap."""
    from ..metrics import resample

    use = rest_mask & (imu.t >= truth.t[0]) & (imu.t <= truth.t[-1])
    if use.sum() < 10:
        return None
    q, _, _ = resample(truth, imu.t[use])
    up_truth = rot.rotate(rot.conj(q), np.array([0.0, 0.0, 1.0])).mean(axis=0)
    up_truth /= np.linalg.norm(up_truth)
    up_acc = imu.acc[use].mean(axis=0)
    up_acc /= np.linalg.norm(up_acc)
    return up_acc, up_truth, float(np.degrees(np.arccos(np.clip(up_acc @ up_truth, -1.0, 1.0))))


def load(path, *, camera: bool = True, groundtruth=None, truth_tilt_fix: bool = False) -> list[Sequence]:
    """``euroc:PATH`` — an ASL folder (containing ``mav0/`` or being it). ``groundtruth`` overrides
    the truth file (EuRoC csv or TUM); ``camera=False`` skips cam0.

    ``meta["truth_rest_tilt_deg"]``: at rest the truth should turn the mean specific force to the
    world's +z; on V1_01 it misses by ≈ 2.8° (a constant body-fixed offset — an IMU-to-truth
    misalignment or accelerometer bias — that every estimator then shows as inclination error).
    ``truth_tilt_fix=True`` removes it: the truth is right-multiplied by the constant rotation
    that makes it agree with the accelerometer at rest (an alignment; off by default, reported)."""
    mav0 = _mav0(Path(path))
    imu_csv = mav0 / "imu0" / "data.csv"
    imu = read_imu_csv(imu_csv)
    meta: dict = {"dataset": "euroc", "body_frame": BODY_FRAME, "nav_frame": NAV_FRAME,
                  "heading_observable": False, "file": str(imu_csv),
                  "licence": "ASL/ETH Zurich (Burri et al., IJRR 2016)", "sensor": "ADIS16448 (VI-Sensor)"}
    sy = mav0 / "imu0" / "sensor.yaml"
    if sy.is_file():
        info = read_sensor_yaml(sy)
        if "T_BS" in info and not _is_identity(info["T_BS"]):
            raise ValueError(f"{sy}: T_BS is not the identity; fgfusion's EuRoC body frame is imu0 and "
                             "this layout's body frame differs (not supported)")
        meta["imu_noise"] = {k: info[k] for k in ("gyroscope_noise_density", "gyroscope_random_walk",
                                                  "accelerometer_noise_density", "accelerometer_random_walk")
                             if k in info}
        meta["sampling_rate_hz"] = info.get("rate_hz", imu.rate_hz)
    else:
        log.warning("EuRoC %s: no imu0/sensor.yaml; assuming body = imu0", mav0)
        meta["sampling_rate_hz"] = imu.rate_hz
    truth = None
    gt = _find_groundtruth(mav0, groundtruth)
    if gt is not None:
        gy = gt.parent / "sensor.yaml"
        if gy.is_file():
            info = read_sensor_yaml(gy)
            if "T_BS" in info and not _is_identity(info["T_BS"]):
                raise ValueError(f"{gy}: ground-truth T_BS is not the identity; expected the truth of the "
                                 "body (= imu0) frame")
        fmt = trajectory.detect_format(gt)
        if fmt not in ("euroc", "tum"):
            raise ValueError(f"EuRoC ground truth {gt}: format {fmt}, expected EuRoC csv or TUM order")
        truth = trajectory.read_trajectory(gt, fmt, frame=NAV_FRAME, name="truth", on_duplicate="drop")
        meta["groundtruth_file"] = str(gt)
    else:
        log.warning("EuRoC %s: no ground truth found (state_groundtruth_estimate0/)", mav0)
    cam = None
    if camera:
        cam, cmeta = _camera(mav0, "cam0")
        meta.update(cmeta)
    rest_s = _rest_duration(imu)
    meta["rest_s"] = rest_s
    meta["rest_mask"] = imu.t < imu.t[0] + rest_s
    if truth is not None:
        tilt = _rest_tilt(imu, truth, meta["rest_mask"])
        if tilt is not None:
            up_acc, up_truth, deg = tilt
            meta["truth_rest_tilt_deg"] = deg
            if deg > 1.0:
                log.info("EuRoC %s: at rest the truth tilts the specific force %.2f° off vertical", mav0, deg)
            if truth_tilt_fix:
                # R_c maps â (accelerometer up) onto the truth's body-up: q_truth ⊗ q_c then turns â to +z
                axis = np.cross(up_acc, up_truth)
                ang = np.arctan2(np.linalg.norm(axis), up_acc @ up_truth)
                q_c = rot.exp(axis / max(np.linalg.norm(axis), 1e-300) * ang)
                truth = OrientationTrack(truth.t, rot.mul(truth.quat_wxyz, q_c), frame=truth.frame,
                                         valid=truth.valid, extras=truth.extras, name=truth.name)
                meta["truth_tilt_fix_wxyz"] = q_c
                log.info("EuRoC %s: truth corrected by a constant %.2f° body rotation (truth_tilt_fix)", mav0, deg)
    name = mav0.parent.name if mav0.name == "mav0" else mav0.name
    return [Sequence(imu=imu, name=name, nav_frame=NAV_FRAME, truth=truth, meta=meta, camera=cam)]
