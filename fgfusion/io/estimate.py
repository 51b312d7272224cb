"""Estimates out where users look: ``fgfusion run ... --out FILE`` (TUM, CSV or a ROS bag).

Formats, chosen by ``format`` or the file's suffix:

* ``tum`` (``.txt``, ``.tum``): ``t tx ty tz qx qy qz qw`` (positions zero), see :mod:`.trajectory`;
* ``csv`` (``.csv``): the header below, one row per estimate;
* ``rosbag1`` (``.bag``) and ``rosbag2`` (a path without suffix, or ``.db3``/``.mcap`` for the
  storage): ``geometry_msgs/PoseWithCovarianceStamped`` on ``/fgfusion/orientation``
  (:func:`fgfusion.io.rosbag.write_track`), so the estimate replays next to the original topics.

CSV columns (``CSV_HEADER``; the ``#`` lines above it say the frame and method)::

    t,qw,qx,qy,qz,c00,c01,c02,c10,c11,c12,c20,c21,c22,bgx,bgy,bgz,valid

``t`` s; ``q`` Hamilton, scalar first, body -> navigation frame; ``cNM`` the 3×3 rotation-error
covariance (rad², right perturbation ``R = R̂·Exp(δθ)``, row-major; empty when the method gives
none); ``bg`` the gyro-bias estimate (rad/s; empty when the method has none); ``valid`` 1/0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..types import OrientationTrack
from . import trajectory

__all__ = ["write_estimate", "read_estimate_csv", "CSV_HEADER", "FORMATS"]

FORMATS = ("tum", "csv", "rosbag1", "rosbag2")
CSV_HEADER = "t,qw,qx,qy,qz,c00,c01,c02,c10,c11,c12,c20,c21,c22,bgx,bgy,bgz,valid"


def _format_of(path: Path, fmt: str | None) -> tuple[str, str]:
    if fmt:
        if fmt not in FORMATS:
            raise ValueError(f"--out-format {fmt!r}: expected one of {', '.join(FORMATS)}")
        return fmt, "mcap" if path.suffix == ".mcap" else "sqlite3"
    suffix = path.suffix.lower()
    if suffix in (".txt", ".tum"):
        return "tum", ""
    if suffix == ".csv":
        return "csv", ""
    if suffix == ".bag":
        return "rosbag1", ""
    if suffix in ("", ".db3", ".mcap"):
        return "rosbag2", "mcap" if suffix == ".mcap" else "sqlite3"
    raise ValueError(f"--out {path}: cannot tell the format from the suffix {suffix!r}; use .txt/.tum (TUM), "
                     ".csv, .bag (ROS 1), a folder name or .mcap (ROS 2), or --out-format")


def write_estimate(path, track: OrientationTrack, *, format: str | None = None, note: str = "") -> tuple[Path, str]:
    """Write ``track``; returns (the path written, the format)."""
    path = Path(path)
    fmt, storage = _format_of(path, format)
    if fmt == "tum":
        return trajectory.write_tum(path, track), fmt
    if fmt == "csv":
        return write_estimate_csv(path, track, note=note), fmt
    from .rosbag import write_track

    if fmt == "rosbag2" and path.suffix in (".db3", ".mcap"):
        path = path.with_suffix("")
    return write_track(path, track, version=1 if fmt == "rosbag1" else 2, storage=storage or "sqlite3"), fmt


def write_estimate_csv(path, track: OrientationTrack, *, note: str = "") -> Path:
    path = Path(path)
    if not path.parent.exists():
        raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")
    n = len(track)
    cov = track.cov.reshape(n, 9) if track.cov is not None else np.full((n, 9), np.nan)
    bias = np.asarray(track.extras.get("gyro_bias", np.full((n, 3), np.nan)), dtype=float)
    if bias.shape != (n, 3):
        bias = np.full((n, 3), np.nan)
    data = np.column_stack([track.t, track.quat_wxyz, cov, bias, track.valid.astype(float)])
    lines = [f"# fgfusion estimate{': ' + note if note else ''}",
             f"# q: Hamilton, scalar first, body -> {track.frame}; c: 3x3 rotation-error covariance rad^2, right "
             "perturbation R = R_est Exp(dtheta), row-major; bg: gyro bias rad/s; empty = not estimated",
             CSV_HEADER]
    with path.open("w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
        for row in data:
            cells = [f"{row[0]:.9f}"] + [f"{v:.12g}" for v in row[1:5]]
            cells += ["" if np.isnan(v) else f"{v:.9g}" for v in row[5:17]]
            cells.append(str(int(row[17])))
            fh.write(",".join(cells) + "\n")
    return path


def read_estimate_csv(path, *, frame: str | None = None) -> OrientationTrack:
    """Read back a file of :func:`write_estimate_csv` (for tests and users' scripts)."""
    path = Path(path)
    header_frame = "nav"
    rows = []
    with path.open("r", encoding="utf-8") as fh:
        for k, raw in enumerate(fh, start=1):
            s = raw.strip()
            if s.startswith("# q:"):
                header_frame = s.split("body -> ", 1)[1].split(";", 1)[0].strip()
                continue
            if not s or s.startswith("#") or s == CSV_HEADER:
                continue
            cells = s.split(",")
            if len(cells) != 18:
                raise ValueError(f"{path}:{k}: expected 18 cells ({CSV_HEADER}), got {len(cells)}")
            rows.append([float(c) if c else np.nan for c in cells])
    d = np.asarray(rows, dtype=float)
    cov = None if np.isnan(d[:, 5:14]).all() else d[:, 5:14].reshape(-1, 3, 3)
    extras = {} if np.isnan(d[:, 14:17]).all() else {"gyro_bias": d[:, 14:17]}
    return OrientationTrack(d[:, 0], d[:, 1:5], cov, frame=frame or header_frame, valid=d[:, 17] > 0.5,
                            extras=extras, name=path.stem)
