"""The camera-to-IMU rotation from a calibration file, for a SLAM stream of camera poses.

* Kalibr ``camchain-imucam.yaml``: ``camN: T_cam_imu`` (4×4, maps IMU-frame points into the
  camera frame), so ``R_imu_cam = R_cam_imuᵀ``;
* an ASL/EuRoC ``sensor.yaml`` of a camera: ``T_BS`` (sensor → body = IMU), so ``R_imu_cam = R_BS``.

Returns the body-from-camera quaternion ``q_imu_cam_wxyz`` (the fusion and the graph's
convention: ``q_nb = q_nav_slam ⊗ q_slam_cam ⊗ q_imu_cam⁻¹``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import rotations as rot

__all__ = ["read_camera_to_imu"]


def _rotation(T: np.ndarray, path: Path, key: str) -> np.ndarray:
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: {key}'s rotation part is not a rotation (|RRᵀ − I| = {err:.2g}, "
                         f"det {np.linalg.det(R):.3f})")
    return rot.normalize(rot.from_matrix(R))


def read_camera_to_imu(path, camera: str = "cam0") -> np.ndarray:
    """``q_imu_cam_wxyz`` from a Kalibr camchain (``camera``'s ``T_cam_imu``) or an ASL sensor.yaml."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"camera calibration {path}: no such file")
    text = path.read_text(errors="replace")
    if "T_BS" in text:
        from .euroc import read_sensor_yaml
        return _rotation(read_sensor_yaml(path)["T_BS"], path, "T_BS")
    m = re.search(rf"^{re.escape(camera)}:\s*$(.*?)(?=^\S|\Z)", text, re.M | re.S)
    block = m.group(1) if m else text
    k = re.search(r"T_cam_imu:\s*\n((?:\s*-\s*\[[^\]]*\]\s*\n?){4})", block)
    if not k:
        raise ValueError(f"{path}: no {camera} T_cam_imu (Kalibr camchain-imucam.yaml) nor T_BS (ASL sensor.yaml)")
    rows = [[float(x) for x in r.split(",")] for r in re.findall(r"\[([^\]]*)\]", k.group(1))]
    if len(rows) != 4 or any(len(r) != 4 for r in rows):
        raise ValueError(f"{path}: {camera} T_cam_imu must be 4 rows of 4 numbers")
    T = np.array(rows)
    return rot.conj(_rotation(T, path, "T_cam_imu"))
