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

Camera-only recordings (``cam0`` without ``imu0``, e.g. ``../shared/data/euroc_mh01_cam0``) load
with ``imu=None``; ground truth in ORB-SLAM3's left-camera form (TUM-shaped rows with ns stamps)
is recognised and mapped to the body (:func:`read_orbslam3_camera_truth`).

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
from ..rest import rest_mask
from ..types import CameraStream, ImuData, OrientationTrack, Sequence
from . import trajectory
from .repair import check_on_invalid, check_units, repair_imu

__all__ = ["load", "read_imu_csv", "read_sensor_yaml", "read_orbslam3_camera_truth", "BODY_FRAME", "NAV_FRAME"]

log = logging.getLogger(__name__)

BODY_FRAME = "euroc_imu0"
NAV_FRAME = "ENU"


def _mav0(path: Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"EuRoC path not found: {path} (expected an ASL folder with mav0/)")
    for sensor in ("imu0", "cam0"):  # a camera-only recording has cam0 and no imu0
        for cand in (path, path / "mav0"):
            if (cand / sensor).is_dir():
                return cand
    raise ValueError(f"EuRoC {path}: not an ASL layout: expected {path}/mav0/imu0/data.csv "
                     f"or {path}/mav0/cam0/data.csv (or the same without mav0/)")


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


def _read_csv_rows(path: Path, ncols: int, what: str, lenient: bool = False):
    """(int64 ns stamps, float rows of the other columns, 1-based line numbers, bad lines). A
    short/garbled row raises naming the file and line, or with ``lenient`` becomes a NaN row (stamp
    -1) listed in the bad lines, for :func:`fgfusion.io.repair.repair_imu` to count."""
    if not path.is_file():
        raise FileNotFoundError(f"EuRoC {what} file not found: {path}")
    ns: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    bad: list[int] = []
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split(",")
            try:
                if len(parts) != ncols:
                    raise ValueError(f"{path}:{lineno}: expected {ncols} comma-separated columns ({what}), "
                                     f"got {len(parts)} (truncated file?)")
                try:
                    row_ns, vals = int(parts[0]), [float(p) for p in parts[1:]]
                except ValueError:
                    raise ValueError(f"{path}:{lineno}: not a numeric {what} row: {s[:80]!r}") from None
            except ValueError:
                if not lenient:
                    raise
                row_ns, vals = -1, [np.nan] * (ncols - 1)
                bad.append(lineno)
            ns.append(row_ns)
            rows.append(vals)
            lines.append(lineno)
    if not ns:
        raise ValueError(f"{path}: no data rows ({what})")
    return np.asarray(ns, dtype=np.int64), np.asarray(rows, dtype=np.float64), np.asarray(lines), bad


def _seconds(ns: np.ndarray) -> np.ndarray:
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9


def read_imu_csv(path: Path, *, on_invalid: str = "mask", max_mask_s: float = 0.25,
                 report: dict | None = None) -> ImuData:
    """``#timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s²]``. Rows that do not parse
    (a short or garbled line) and NaN values go through :func:`fgfusion.io.repair.repair_imu`
    (``on_invalid``); the counts land in ``report["imu"]`` when a dict is given."""
    path = Path(path)
    what = "imu0: t[ns], gyr xyz, acc xyz"
    check_on_invalid(on_invalid)
    ns, d, lines, bad = _read_csv_rows(path, 7, what, lenient=on_invalid != "error")
    t = np.where(ns >= 0, _seconds(ns), np.nan)
    if bad:
        log.warning("EuRoC %s: %d line(s) do not parse as 7 numbers (lines %s); treated as invalid",
                    path, len(bad), bad[:10])
    t, f, mask, rep = repair_imu(str(path), t, {"gyr": d[:, 0:3], "acc": d[:, 3:6]}, on_invalid=on_invalid,
                                 rows=lines, row_word="line", max_mask_s=max_mask_s)
    if report is not None:
        report["imu"] = rep.as_dict()
    return ImuData(t, f["gyr"], f["acc"], None, frame=BODY_FRAME, mask=mask)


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


def _is_ns_tum(path: Path) -> bool:
    """A TUM-shaped file whose first column is in nanoseconds (ORB-SLAM3's evaluation ground
    truth writes EuRoC's ns stamps there, e.g. ``1403636580863555584.0000000000``; TUM's are s)."""
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for raw in fh:
            s = raw.strip()
            if s and not s.startswith("#"):
                parts = s.split()
                try:
                    return len(parts) == 8 and float(parts[0]) > 1e14  # 1e14 s would be 3 Myr
                except ValueError:
                    return False
    return False


def read_orbslam3_camera_truth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORB-SLAM3's ``evaluation/Ground_truth/EuRoC_left_cam/*.txt``: rows ``t_ns tx ty tz a b c d``
    of the **left camera** (cam0), not the body: the position is the camera centre and the
    quaternion, read w-first ``(a, b, c, d)``, is the camera's *inverse* (world -> camera), so
    ``q_world_cam = conj([a, b, c, d])``. Checked on MH_01: it equals EuRoC's own body truth
    times ``T_BS`` to 3 decimals and agrees with KLT and MonoSLAM on the images (read as the
    x-first body quaternion the images rotate about the wrong axes). Only the positions matter to
    ORB-SLAM3's ATE script, which is how the convention went unnoticed there.

    Returns ``(t s, p_world_cam (N, 3), q_world_cam_wxyz (N, 4))``; ``t`` parsed exactly from the
    integer part of the ns stamp (a float64 rounds 19 digits)."""
    ns, rows = [], []
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 columns 't_ns tx ty tz qw qx qy qz', "
                                 f"got {len(parts)}")
            try:
                ns.append(int(parts[0].split(".")[0]))
                rows.append([float(v) for v in parts[1:]])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: not a numeric ground-truth row: {s[:80]!r}") from None
    if not ns:
        raise ValueError(f"{path}: no data rows (ground truth)")
    d = np.asarray(rows)
    q = d[:, 3:7]
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > 1e-3
    if bad.any():
        raise ValueError(f"{path}: row {int(np.argmax(bad)) + 1}: quaternion norm {norm[bad][0]:.4g}, expected 1")
    return _seconds(np.asarray(ns, dtype=np.int64)), d[:, 0:3], rot.conj(q / norm[:, None])


def _camera_truth_to_body(t, p_wc, q_wc, T_BS: np.ndarray, path: Path) -> OrientationTrack:
    """Body truth from the camera's: ``R_WB = R_WC · R_BSᵀ``, ``p_WB = p_WC − R_WB · t_BS``."""
    q_bc = rot.from_matrix(T_BS[:3, :3])
    q_wb = rot.normalize(rot.mul(q_wc, rot.conj(q_bc)))
    p_wb = p_wc - rot.rotate(q_wb, np.broadcast_to(T_BS[:3, 3], p_wc.shape))
    return _truth_track(t, q_wb, p_wb, path)


def _truth_track(t, q_wb, p_wb, path: Path) -> OrientationTrack:
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        log.info("EuRoC %s: %d repeated ground-truth stamps dropped", path, int((~keep).sum()))
    return OrientationTrack(t[keep], q_wb[keep], frame=NAV_FRAME, extras={"position": p_wb[keep]},
                            name="truth")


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


def _camera(mav0: Path, name: str = "cam0", scale: float = 1.0) -> tuple[CameraStream | None, dict]:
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
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"euroc: camera_scale={scale!r}; expected 0 < scale <= 1")
    w_out, h_out = int(round(width * scale)), int(round(height * scale))
    if scale != 1.0:
        # pixel centres: u' + 0.5 = s (u + 0.5); the distortion acts on normalised coordinates
        K = K.copy()
        K[0, 0], K[1, 1] = K[0, 0] * w_out / width, K[1, 1] * h_out / height
        K[0, 2] = (K[0, 2] + 0.5) * w_out / width - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * h_out / height - 0.5

    def frame(i: int, _files=tuple(files)) -> np.ndarray:
        import cv2

        img = cv2.imread(str(_files[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"EuRoC {name}: cannot read image {_files[i]} (expected an 8-bit PNG)")
        if img.shape != (height, width):
            raise ValueError(f"EuRoC {name}: image {_files[i]} is {img.shape[1]}x{img.shape[0]}, "
                             f"sensor.yaml says {width}x{height}")
        if (w_out, h_out) != (width, height):
            img = cv2.resize(img, (w_out, h_out), interpolation=cv2.INTER_AREA)
        return img

    cam = CameraStream(_seconds(np.asarray(stamps, dtype=np.int64)), frame, K, w_out, h_out, dist=dist,
                       q_imu_cam_wxyz=rot.from_matrix(T[:3, :3]), p_imu_cam=T[:3, 3].copy(), name=name)
    return cam, {f"{name}_missing": missing, f"{name}_files": [str(f) for f in files]}


def _rest_tilt(imu: ImuData, truth: OrientationTrack, at_rest: np.ndarray):
    """During the initial rest: the body-frame up direction per the accelerometer (mean specific
    force) and per the truth, and the angle between them (deg). None when they do not overlap."""
    from ..metrics import resample

    use = at_rest & (imu.t >= truth.t[0]) & (imu.t <= truth.t[-1])
    if use.sum() < 10:
        return None
    q, _, _ = resample(truth, imu.t[use])
    up_truth = rot.rotate(rot.conj(q), np.array([0.0, 0.0, 1.0])).mean(axis=0)
    up_truth /= np.linalg.norm(up_truth)
    up_acc = imu.acc[use].mean(axis=0)
    up_acc /= np.linalg.norm(up_acc)
    return up_acc, up_truth, float(np.degrees(rot.angle_between_vectors(up_acc, up_truth)))


def load(path, *, camera: bool = True, groundtruth=None, truth_tilt_fix: bool = False,
         groundtruth_format: str = "auto", camera_scale: float = 1.0, on_invalid: str = "mask",
         max_mask_s: float = 0.25) -> list[Sequence]:
    """``euroc:PATH`` — an ASL folder (containing ``mav0/`` or being it). ``groundtruth`` overrides
    the truth file (EuRoC csv or TUM); ``camera=False`` skips cam0; ``camera_scale`` (≤ 1)
    resizes the images on reading (area interpolation) and scales the intrinsics with them
    (``camera_scale=0.5``: 376×240 from EuRoC's 752×480).

    A folder with ``cam0`` and no ``imu0`` is a camera-only recording: ``imu`` is ``None``
    (only camera methods run on it, e.g. ``monoslam``), ``meta["camera_only"] = True``.

    ``groundtruth_format``: ``"auto"`` (EuRoC csv, TUM, or — a TUM-shaped file with ns stamps —
    ORB-SLAM3's left-camera truth), ``"euroc"``, ``"tum"``, ``"orbslam3_cam0"``
    (:func:`read_orbslam3_camera_truth`; mapped to the body with cam0's ``T_BS``).

    ``meta["truth_rest_tilt_deg"]``: at rest the truth should turn the mean specific force to the
    world's +z; on V1_01 it misses by ≈ 2.8° (a constant body-fixed offset — an IMU-to-truth
    misalignment or accelerometer bias — that every estimator then shows as inclination error).
    ``truth_tilt_fix=True`` removes it: the truth is right-multiplied by the constant rotation
    that makes it agree with the accelerometer at rest (an alignment; off by default, reported).
    ``on_invalid``: IMU rows that are NaN, garbled, repeated or swapped are repaired and counted
    (``meta["repairs"]``, :mod:`fgfusion.io.repair`) or, with ``"error"``, refused."""
    if groundtruth_format not in ("auto", "euroc", "tum", "orbslam3_cam0"):
        raise ValueError(f"euroc: groundtruth_format={groundtruth_format!r}; expected auto, euroc, tum "
                         "or orbslam3_cam0")
    mav0 = _mav0(Path(path))
    imu_csv = mav0 / "imu0" / "data.csv"
    repairs: dict = {}
    imu = (read_imu_csv(imu_csv, on_invalid=on_invalid, max_mask_s=max_mask_s, report=repairs)
           if (mav0 / "imu0").is_dir() else None)
    meta: dict = {"dataset": "euroc", "body_frame": BODY_FRAME, "nav_frame": NAV_FRAME, "repairs": repairs,
                  "heading_observable": False, "file": str(imu_csv if imu is not None else mav0 / "cam0"),
                  "licence": "ASL/ETH Zurich (Burri et al., IJRR 2016)", "sensor": "ADIS16448 (VI-Sensor)"}
    if imu is not None:
        meta["unit_warnings"] = check_units(str(imu_csv), imu.gyr, imu.acc, t=imu.t)
    sy = mav0 / "imu0" / "sensor.yaml"
    if imu is None:
        meta["camera_only"] = True
        meta["sensor"] = "VI-Sensor cam0 (no IMU in this recording)"
        if not camera:
            raise ValueError(f"EuRoC {mav0}: no imu0 and camera=False: nothing to load")
    elif sy.is_file():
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
    cam = None
    if camera:
        cam, cmeta = _camera(mav0, "cam0", float(camera_scale))
        meta.update(cmeta)
        if cam is None and imu is None:
            raise ValueError(f"EuRoC {mav0}: no imu0 and no readable cam0 images: nothing to load")
    truth = None
    gt = _find_groundtruth(mav0, groundtruth)
    if gt is not None:
        gy = gt.parent / "sensor.yaml"
        if gy.is_file():
            info = read_sensor_yaml(gy)
            if "T_BS" in info and not _is_identity(info["T_BS"]):
                raise ValueError(f"{gy}: ground-truth T_BS is not the identity; expected the truth of the "
                                 "body (= imu0) frame")
        fmt = groundtruth_format
        if fmt == "auto":
            fmt = "orbslam3_cam0" if gt.suffix == ".txt" and _is_ns_tum(gt) else trajectory.detect_format(gt)
        if fmt == "orbslam3_cam0":
            cam_yaml = mav0 / "cam0" / "sensor.yaml"
            cinfo = read_sensor_yaml(cam_yaml)
            if "T_BS" not in cinfo:
                raise ValueError(f"{cam_yaml}: missing T_BS (needed to map ORB-SLAM3's camera truth {gt} "
                                 "to the body)")
            t, p_wc, q_wc = read_orbslam3_camera_truth(gt)
            truth = _camera_truth_to_body(t, p_wc, q_wc, cinfo["T_BS"], gt)
            log.info("EuRoC %s: ground truth %s read as ORB-SLAM3's left-camera truth (ns stamps; "
                     "q_world_cam = conj of the w-first quaternion), mapped to the body by cam0's T_BS",
                     mav0, gt.name)
        elif fmt in ("euroc", "tum"):
            truth = trajectory.read_trajectory(gt, fmt, frame=NAV_FRAME, name="truth", on_duplicate="drop")
        else:
            raise ValueError(f"EuRoC ground truth {gt}: format {fmt}, expected EuRoC csv or TUM order")
        meta["groundtruth_file"] = str(gt)
        meta["groundtruth_format"] = fmt
    else:
        log.warning("EuRoC %s: no ground truth found (state_groundtruth_estimate0/)", mav0)
    name = mav0.parent.name if mav0.name == "mav0" else mav0.name
    if imu is None:
        return [Sequence(imu=None, name=name, nav_frame=NAV_FRAME, truth=truth, meta=meta, camera=cam)]
    rest_s = _rest_duration(imu)
    meta["rest_s"] = rest_s
    meta["rest_mask"] = rest_mask(imu.t, rest_s)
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
    return [Sequence(imu=imu, name=name, nav_frame=NAV_FRAME, truth=truth, meta=meta, camera=cam)]
