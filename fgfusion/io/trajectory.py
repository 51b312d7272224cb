"""Trajectory files: readers and writers for TUM, EuRoC csv, OpenVINS (TUM + covariance) and KITTI.

Every reader returns an :class:`~fgfusion.types.OrientationTrack` whose quaternion maps the
trajectory's body (camera / IMU) frame into the file's world frame (``frame`` argument, default
``"world"``), with the positions (m, world frame) in ``extras["position"]`` (N, 3).

Formats (one pose per line; ``#`` starts a comment):

* ``tum``: ``t tx ty tz qx qy qz qw`` — seconds, space separated, quaternion x-first;
* ``euroc``: ``#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z[,v_x,v_y,v_z,bw_x,bw_y,bw_z,ba_x,ba_y,ba_z]``
  — integer nanoseconds, comma separated, quaternion **w-first**; optional velocity (m/s) and
  gyro/accelerometer biases go to ``extras["velocity"]``, ``extras["gyro_bias"]``,
  ``extras["acc_bias"]``;
* ``openvins``: TUM order + 12 covariance columns ``Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11 Pt12 Pt13
  Pt22 Pt23 Pt33`` (upper triangles of the orientation (rad²) and position (m²) covariances, as
  OpenVINS's ``ov_eval`` loader reads them). OpenVINS's orientation error is its JPL local error,
  which for the body-to-world rotation is the right (body-frame) perturbation — our convention —
  so it becomes ``track.cov`` unchanged; the position covariance goes to ``extras["position_cov"]``;
* ``kitti``: 12 numbers per line, the row-major 3×4 ``[R | t]`` of the body-to-world pose, no time
  stamps: pass ``rate_hz`` or ``times`` (a file with one time per line, or an array). With neither,
  a sibling ``<stem>_times.txt`` or ``times.txt`` is used when present (logged).

Quaternions in files are rounded (6 decimals are common), so readers normalise rows whose norm is
within ``1e-3`` of one; any other row raises ``ValueError`` naming the file and line.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import rotations as rot
from ..types import OrientationTrack

__all__ = [
    "FORMATS", "detect_format", "read_trajectory", "read_tum", "read_euroc_csv", "read_openvins",
    "read_kitti", "write_trajectory", "write_tum", "write_euroc_csv", "write_openvins", "write_kitti",
]

log = logging.getLogger(__name__)

FORMATS = ("tum", "euroc", "openvins", "kitti")
_NORM_TOL = 1e-3


# ----------------------------------------------------------------------------------------------
# reading helpers

def _read_rows(path: Path, sep: str | None) -> tuple[np.ndarray, list[int], list[str]]:
    """Numeric rows of a text file (comments and blank lines skipped), their 1-based line numbers
    and the comment lines. Rows of unequal length raise a ValueError naming the line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    rows: list[list[float]] = []
    lines: list[int] = []
    comments: list[str] = []
    width = None
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            s = raw.strip()
            if not s:
                continue
            if s.startswith("#"):
                comments.append(s)
                continue
            parts = [p for p in (s.split(sep) if sep else s.split())]
            if sep:
                parts = [p.strip() for p in parts if p.strip()]
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                if not rows and width is None:
                    # an uncommented header line (e.g. "timestamp,x,y,...") before the data
                    comments.append(s)
                    continue
                raise ValueError(f"{path}:{lineno}: not a numeric row: {s[:80]!r}") from None
            if width is None:
                width = len(vals)
            elif len(vals) != width:
                raise ValueError(f"{path}:{lineno}: expected {width} columns like the first data row, "
                                 f"got {len(vals)} (truncated or mixed file?)")
            rows.append(vals)
            lines.append(lineno)
    if not rows:
        raise ValueError(f"{path}: no data rows (empty file or only comments)")
    return np.asarray(rows, dtype=np.float64), lines, comments


def _checked_quats(path: Path, q_wxyz: np.ndarray, lines: list[int]) -> np.ndarray:
    n = np.linalg.norm(q_wxyz, axis=1)
    bad = ~np.isfinite(n) | (np.abs(n - 1.0) > _NORM_TOL)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{path}:{lines[i]}: quaternion norm {n[i]:.6g} is not 1 (within {_NORM_TOL}); "
                         "expected a unit quaternion")
    return q_wxyz / n[:, None]


def _checked_times(path: Path, t: np.ndarray, lines: list[int], on_duplicate: str = "error") -> np.ndarray:
    """Times must increase. Repeated stamps (real TUM RGB-D and VIO files have a few) raise unless
    ``on_duplicate="drop"``; the caller then keeps the first row of each stamp (returned index)."""
    t = np.asarray(t, dtype=float)
    d = np.diff(t)
    if (d < 0).any():
        i = int(np.flatnonzero(d < 0)[0]) + 1
        raise ValueError(f"{path}:{lines[i]}: time stamp {t[i]!r} goes backwards "
                         f"(previous {t[i - 1]!r}); expected strictly increasing times")
    dup = np.flatnonzero(d == 0) + 1
    if dup.size:
        if on_duplicate != "drop":
            i = int(dup[0])
            raise ValueError(f"{path}:{lines[i]}: time stamp {t[i]!r} repeats the previous row's; "
                             f"expected strictly increasing times (pass on_duplicate='drop' to keep "
                             f"the first row of each repeated stamp)")
        log.warning("%s: %d repeated time stamp(s) dropped (first at line %d); the first row of each "
                    "stamp is kept", path, dup.size, lines[int(dup[0])])
    keep = np.ones(t.shape[0], bool)
    keep[dup] = False
    return keep


def _need_cols(path: Path, data: np.ndarray, k: int, fmt: str, lines: list[int]) -> None:
    if data.shape[1] < k:
        raise ValueError(f"{path}:{lines[0]}: {fmt} rows need at least {k} columns, got {data.shape[1]}")


# ----------------------------------------------------------------------------------------------
# readers

def _keep(data: np.ndarray, lines: list[int], keep: np.ndarray) -> tuple[np.ndarray, list[int]]:
    return data[keep], [ln for ln, k in zip(lines, keep, strict=True) if k]


def _tum_rows(path: Path, columns: int, what: str, on_duplicate: str):
    """The rows of a TUM-order file (``t tx ty tz qx qy qz qw`` first) with at least ``columns``
    columns, stamps and quaternions checked: ``(data, t, q_wxyz)``."""
    data, lines, _ = _read_rows(path, None)
    _need_cols(path, data, columns, what, lines)
    data, lines = _keep(data, lines, _checked_times(path, data[:, 0], lines, on_duplicate))
    return data, data[:, 0], _checked_quats(path, rot.xyzw_to_wxyz(data[:, 4:8]), lines)


def read_tum(path, *, frame: str = "world", name: str = "", on_duplicate: str = "error") -> OrientationTrack:
    """``t tx ty tz qx qy qz qw`` per line."""
    path = Path(path)
    data, t, q = _tum_rows(path, 8, "TUM", on_duplicate)
    return OrientationTrack(t, q, frame=frame, extras={"position": data[:, 1:4].copy()},
                            name=name or path.stem)


def read_openvins(path, *, frame: str = "world", name: str = "", on_duplicate: str = "error") -> OrientationTrack:
    """TUM order + 12 covariance columns (see the module docstring)."""
    path = Path(path)
    data, t, q = _tum_rows(path, 20, "OpenVINS (TUM + 12 covariance)", on_duplicate)
    return OrientationTrack(t, q, cov=_sym_from_upper(data[:, 8:14]), frame=frame,
                            extras={"position": data[:, 1:4].copy(),
                                    "position_cov": _sym_from_upper(data[:, 14:20])},
                            name=name or path.stem)


def _sym_from_upper(u: np.ndarray) -> np.ndarray:
    """(N, 6) ``a11 a12 a13 a22 a23 a33`` -> (N, 3, 3) symmetric."""
    c = np.empty((u.shape[0], 3, 3))
    idx = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    for k, (i, j) in enumerate(idx):
        c[:, i, j] = u[:, k]
        c[:, j, i] = u[:, k]
    return c


def _upper_from_sym(c: np.ndarray) -> np.ndarray:
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    return np.stack([c[:, 0, 0], c[:, 0, 1], c[:, 0, 2], c[:, 1, 1], c[:, 1, 2], c[:, 2, 2]], axis=1)


def _read_euroc_int_times(path: Path, lines: list[int]) -> np.ndarray:
    """Exact integer nanoseconds of the first column (float parsing loses the last digits)."""
    wanted = set(lines)
    out = []
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, raw in enumerate(fh, start=1):
            if lineno in wanted:
                out.append(int(raw.split(",", 1)[0].strip().split(".")[0]))
    return np.asarray(out, dtype=np.int64)


def read_euroc_csv(path, *, frame: str = "world", name: str = "", on_duplicate: str = "error") -> OrientationTrack:
    """EuRoC's ``state_groundtruth_estimate0/data.csv`` (or any csv in that column order)."""
    path = Path(path)
    data, lines, _ = _read_rows(path, ",")
    _need_cols(path, data, 8, "EuRoC csv", lines)
    ns = _read_euroc_int_times(path, lines)
    keep = _checked_times(path, ns.astype(float), lines, on_duplicate)
    data, lines = _keep(data, lines, keep)
    ns = ns[keep]
    # absolute seconds (float64 keeps ~0.2 µs at 1.4e9 s)
    t = (ns // 1_000_000_000).astype(float) + (ns % 1_000_000_000) * 1e-9
    q = _checked_quats(path, data[:, 4:8], lines)
    extras = {"position": data[:, 1:4].copy()}
    if data.shape[1] >= 17:
        extras["velocity"] = data[:, 8:11].copy()
        extras["gyro_bias"] = data[:, 11:14].copy()
        extras["acc_bias"] = data[:, 14:17].copy()
    return OrientationTrack(t, q, frame=frame, extras=extras, name=name or path.stem)


def read_kitti(path, *, rate_hz: float | None = None, times=None, t0: float = 0.0,
               frame: str = "world", name: str = "", on_duplicate: str = "error") -> OrientationTrack:
    """KITTI 3×4 rows; time from ``times`` (file or array), else ``rate_hz`` (starting at ``t0``)."""
    path = Path(path)
    data, lines, _ = _read_rows(path, None)
    if data.shape[1] != 12:
        raise ValueError(f"{path}:{lines[0]}: KITTI rows need 12 columns (row-major 3x4 [R|t]), "
                         f"got {data.shape[1]}")
    n = data.shape[0]
    if times is None and rate_hz is None:
        for cand in (path.with_name(path.stem + "_times.txt"), path.with_name("times.txt")):
            if cand.is_file():
                log.info("KITTI %s: time stamps from %s", path, cand)
                times = cand
                break
    if times is not None:
        if isinstance(times, str | Path):
            tdata, _, _ = _read_rows(Path(times), None)
            t = tdata[:, 0]
            src = str(times)
        else:
            t = np.asarray(times, dtype=float).ravel()
            src = "times"
        if t.shape[0] != n:
            raise ValueError(f"{path}: {n} poses but {t.shape[0]} time stamps in {src}")
    elif rate_hz is not None:
        if not rate_hz > 0:
            raise ValueError(f"KITTI {path}: rate_hz must be positive, got {rate_hz}")
        t = t0 + np.arange(n) / float(rate_hz)
    else:
        raise ValueError(f"KITTI file {path} has no time stamps: pass rate_hz=... or times=FILE")
    keep = _checked_times(path, t, lines, on_duplicate)
    data, lines = _keep(data, lines, keep)
    t, n = t[keep], int(keep.sum())
    m = data.reshape(n, 3, 4)
    R = m[:, :, :3]
    # rows are rounded: accept near-orthonormal matrices, reject anything else
    err = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = (err > 1e-3) | ~np.isfinite(err)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{path}:{lines[i]}: rotation block is not orthonormal (|RRᵀ−I| = {err[i]:.3g})")
    q = rot.from_matrix(R)
    return OrientationTrack(t, q, frame=frame, extras={"position": m[:, :, 3].copy()},
                            name=name or path.stem)


def detect_format(path) -> str:
    """Guess the format from the first data row: commas -> euroc; 12 columns -> kitti; 20 ->
    openvins; 8 -> tum."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file not found: {path}")
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for raw in fh:
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            if "," in s:
                first = s.split(",", 1)[0].strip()
                try:
                    float(first)
                except ValueError:
                    continue  # uncommented csv header
                return "euroc"
            k = len(s.split())
            if k == 12:
                return "kitti"
            if k >= 20:
                return "openvins"
            if k == 8:
                return "tum"
            raise ValueError(f"{path}: cannot tell the trajectory format from a row of {k} columns "
                             f"(expected 8 TUM, 20 OpenVINS, 12 KITTI, or a comma separated EuRoC csv)")
    raise ValueError(f"{path}: no data rows (empty file or only comments)")


def read_trajectory(path, format: str = "auto", **kwargs) -> OrientationTrack:
    """Read any supported trajectory file; ``kwargs`` go to the format's reader
    (``frame``, ``name``, ``on_duplicate`` = "error" | "drop"; KITTI: ``rate_hz``, ``times``, ``t0``)."""
    fmt = detect_format(path) if format == "auto" else format.lower()
    readers = {"tum": read_tum, "euroc": read_euroc_csv, "openvins": read_openvins, "kitti": read_kitti}
    if fmt not in readers:
        raise ValueError(f"trajectory format {format!r}: expected one of auto, {', '.join(FORMATS)}")
    return readers[fmt](path, **kwargs)


# ----------------------------------------------------------------------------------------------
# writers

def _positions(track: OrientationTrack, positions) -> np.ndarray:
    if positions is None:
        positions = track.extras.get("position")
    if positions is None:
        return np.zeros((len(track), 3))
    p = np.asarray(positions, dtype=float)
    if p.shape != (len(track), 3):
        raise ValueError(f"positions: expected shape ({len(track)}, 3), got {p.shape}")
    return p


def _prepare(path) -> Path:
    path = Path(path)
    if path.parent and not path.parent.exists():
        raise FileNotFoundError(f"cannot write {path}: folder {path.parent} does not exist")
    return path


def write_tum(path, track: OrientationTrack, positions=None, *, header: bool = True) -> Path:
    """TUM ``t tx ty tz qx qy qz qw``; positions from the argument, else ``extras["position"]``,
    else zeros (an orientation-only track)."""
    path = _prepare(path)
    p = _positions(track, positions)
    q = rot.wxyz_to_xyzw(rot.canonical(track.quat_wxyz))
    data = np.column_stack([track.t, p, q])
    hdr = f"timestamp tx ty tz qx qy qz qw  (frame {track.frame})" if header else ""
    np.savetxt(path, data, fmt=["%.9f"] + ["%.9f"] * 7, header=hdr, comments="# ")
    return path


def write_openvins(path, track: OrientationTrack, positions=None, position_cov=None,
                   *, header: bool = True) -> Path:
    """TUM order + the 12 covariance columns; missing covariances are written as zeros."""
    path = _prepare(path)
    n = len(track)
    p = _positions(track, positions)
    q = rot.wxyz_to_xyzw(rot.canonical(track.quat_wxyz))
    cr = track.cov if track.cov is not None else np.zeros((n, 3, 3))
    if position_cov is None:
        position_cov = track.extras.get("position_cov", np.zeros((n, 3, 3)))
    cp = np.asarray(position_cov, dtype=float)
    if cp.shape != (n, 3, 3):
        raise ValueError(f"position_cov: expected shape ({n}, 3, 3), got {cp.shape}")
    data = np.column_stack([track.t, p, q, _upper_from_sym(cr), _upper_from_sym(cp)])
    hdr = ("timestamp(s) tx ty tz qx qy qz qw Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 "
           "Pt11 Pt12 Pt13 Pt22 Pt23 Pt33" if header else "")
    np.savetxt(path, data, fmt=["%.9f"] * 8 + ["%.9e"] * 12, header=hdr, comments="# ")
    return path


def write_euroc_csv(path, track: OrientationTrack, positions=None, *, header: bool = True) -> Path:
    """EuRoC csv: integer nanoseconds, position, quaternion w-first (+ velocity and biases when the
    track carries ``extras["velocity"]``, ``["gyro_bias"]``, ``["acc_bias"]``)."""
    path = _prepare(path)
    p = _positions(track, positions)
    q = rot.canonical(track.quat_wxyz)
    ns = np.round(track.t * 1e9).astype(np.int64)
    extra_keys = ("velocity", "gyro_bias", "acc_bias")
    has_extra = all(k in track.extras for k in extra_keys)
    cols = ["#timestamp [ns]", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]",
            "q_RS_w []", "q_RS_x []", "q_RS_y []", "q_RS_z []"]
    body = np.column_stack([p, q])
    if has_extra:
        cols += ["v_RS_R_x [m s^-1]", "v_RS_R_y [m s^-1]", "v_RS_R_z [m s^-1]",
                 "b_w_RS_S_x [rad s^-1]", "b_w_RS_S_y [rad s^-1]", "b_w_RS_S_z [rad s^-1]",
                 "b_a_RS_S_x [m s^-2]", "b_a_RS_S_y [m s^-2]", "b_a_RS_S_z [m s^-2]"]
        body = np.column_stack([body] + [np.asarray(track.extras[k], float) for k in extra_keys])
    with path.open("w", encoding="utf-8") as fh:
        if header:
            fh.write(",".join(cols) + "\n")
        for k in range(len(track)):
            fh.write(str(int(ns[k])) + "," + ",".join(f"{v:.9f}" for v in body[k]) + "\n")
    return path


def write_kitti(path, track: OrientationTrack, positions=None, *, times_path=None) -> Path:
    """KITTI 3×4 rows (no header, no time); ``times_path`` also writes the time stamps."""
    path = _prepare(path)
    p = _positions(track, positions)
    R = rot.to_matrix(track.quat_wxyz)
    m = np.concatenate([R, p[:, :, None]], axis=2).reshape(len(track), 12)
    np.savetxt(path, m, fmt="%.9e")
    if times_path is not None:
        np.savetxt(_prepare(times_path), track.t, fmt="%.9f")
    return path


def write_trajectory(path, track: OrientationTrack, format: str = "tum", **kwargs) -> Path:
    writers = {"tum": write_tum, "euroc": write_euroc_csv, "openvins": write_openvins, "kitti": write_kitti}
    fmt = format.lower()
    if fmt not in writers:
        raise ValueError(f"trajectory format {format!r}: expected one of {', '.join(FORMATS)}")
    return writers[fmt](path, track, **kwargs)
