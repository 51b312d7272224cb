"""RepoIMU (Szczęsna et al., ICCVG 2016): one ``;``-separated trial file (pendulum or TStick).

File layout: two header lines, then ``Time [s]; Vicon W;X;Y;Z; acc X;Y;Z [m/s²]; gyr X;Y;Z
[rad/s]; mag X;Y;Z [normalised]`` (the TStick file ends each row with an extra ``;``).

Quirks handled — reported, never silently fixed:

* truth rows whose quaternion is not unit (``| |q| − 1 | > 1e-3``: Vicon glitches) or not a number
  (NaN, or a cell that does not parse, such as the ``-8,00E-05`` decimal-comma cell of
  Test02a segment 3) get ``truth.valid = False`` and a finite placeholder (the previous valid
  quaternion); their 1-based file line numbers are in ``meta["masked_rows"]`` and logged;
* repeated time stamps (three zero steps per pendulum file): ``ImuData`` needs strictly
  increasing time, so the later row of each repeat is dropped and listed in
  ``meta["dropped_rows"]`` (logged);
* irregular steps (pendulum ≈ 90.9 Hz nominal, hundreds of gaps > 0.02 s) are kept as they are;
* a non-finite IMU value raises ``ValueError`` naming the line.

``meta["rest_s"]``/``rest_mask``: the initial stillness (first 0.1 s mean of ``|gyr|`` above
0.1 rad/s, minus 0.5 s).

Frames: body ``"repoimu_imu"`` (the IMU's axes); ``mag`` is unit-free (``mag_unit="normalised"``).
The truth is the Vicon orientation of the marker body in the Vicon world. What the data show
(``meta["frame_check"]``: the gyro compared with the truth's body rates, and gravity at the start):

* TStick: Vicon world z up; truth body ≈ IMU frame (within ≈ 2.6°); the navigation frame is
  then named ``"ENU"`` (z up, right-handed; heading = Vicon's, not magnetic north), so the peers
  and the EKF run on it; only inclination is comparable (``meta["heading_observable"]``);
* pendulum: the Vicon world's vertical is its x axis and the marker body is turned ≈ 180° about z
  against the IMU; the navigation frame is named ``"repoimu_vicon"`` and the estimators, which
  work in ENU/NED, cannot be scored against this truth without an alignment
  (``meta["truth_body_is_imu"] = False``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import rotations as rot
from ..rest import rest_mask
from ..types import ImuData, OrientationTrack, Sequence
from .repair import check_units, repair_imu

__all__ = ["load", "BODY_FRAME"]

log = logging.getLogger(__name__)

BODY_FRAME = "repoimu_imu"
_NORM_TOL = 1e-3


def _parse(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"RepoIMU file not found: {path}")
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    if len(lines) < 3 or "Vicon" not in lines[0]:
        raise ValueError(f"RepoIMU {path}: expected two header lines starting with "
                         "'Time;Vicon Orientation;...;IMU Acceleration;...' then data rows")
    rows, linenos, unparsable = [], [], []
    for k, raw in enumerate(lines[2:], start=3):
        s = raw.strip()
        if not s:
            continue
        cells = s.split(";")
        if len(cells) > 14 and all(not c.strip() for c in cells[14:]):
            cells = cells[:14]  # TStick's trailing ';'
        if len(cells) != 14:
            raise ValueError(f"{path}:{k}: expected 14 ';'-separated columns (time, quaternion wxyz, "
                             f"acc xyz, gyr xyz, mag xyz), got {len(cells)} (truncated file?)")
        vals = []
        for c in cells:
            try:
                vals.append(float(c))
            except ValueError:
                vals.append(np.nan)
        if any(np.isnan(v) for v in vals) and any(not _isfloat(c) for c in cells):
            unparsable.append(k)
        rows.append(vals)
        linenos.append(k)
    if not rows:
        raise ValueError(f"RepoIMU {path}: no data rows after the two header lines")
    return np.asarray(rows, dtype=np.float64), np.asarray(linenos), unparsable


def _isfloat(c: str) -> bool:
    try:
        float(c)
        return True
    except ValueError:
        return False


def _frame_check(t, q, valid, gyr, acc) -> dict:
    """Compare the gyro with the truth's body-frame rates (best constant rotation between them)
    and look at gravity in the truth's world over the first 0.5 s."""
    from scipy.spatial.transform import Rotation

    dt = np.diff(t)
    i = np.flatnonzero(valid[:-1] & valid[1:] & (dt > 0))
    out: dict = {}
    if i.size > 50:
        wb = rot.log(rot.mul(rot.conj(q[i]), q[i + 1])) / dt[i, None]
        g = 0.5 * (gyr[i] + gyr[i + 1])
        M, _ = Rotation.align_vectors(g, wb)
        res = np.linalg.norm(g - M.apply(wb), axis=1)
        out["imu_to_truth_body_deg"] = float(np.degrees(M.magnitude()))
        out["gyro_fit_residual_rad_s"] = float(np.median(res))
    first = valid & (t < t[0] + 0.5)
    if first.sum() >= 5:
        a = rot.rotate(q[first], acc[first]).mean(axis=0)
        out["world_up_from_acc"] = (a / np.linalg.norm(a)).tolist()
    return out


def load(path, *, nav: str = "auto", on_invalid: str = "mask", max_mask_s: float = 0.25) -> list[Sequence]:
    """``repoimu:FILE``. ``nav``: ``"auto"`` names the navigation frame ``"ENU"`` when the data show
    a z-up Vicon world and a truth body close to the IMU frame (TStick), else ``"repoimu_vicon"``;
    ``"vicon"`` always uses ``"repoimu_vicon"``. ``on_invalid``: see :mod:`fgfusion.io.repair`
    (the default drops repeated stamps and masks short NaN runs, counted in ``meta["repairs"]``)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.csv"))
        if not files:
            raise ValueError(f"RepoIMU folder {path}: no .csv trial files")
        return [s for f in files for s in load(f, nav=nav, on_invalid=on_invalid, max_mask_s=max_mask_s)]
    d, lines, unparsable = _parse(path)
    # time and IMU defects: repaired and counted, or refused (fgfusion.io.repair); the truth follows
    t, f, imu_mask, rep = repair_imu(str(path), d[:, 0], {"acc": d[:, 5:8], "gyr": d[:, 8:11], "mag": d[:, 11:14]},
                                     on_invalid=on_invalid, rows=lines, row_word="line",
                                     max_mask_s=max_mask_s)
    idx = np.searchsorted(lines, rep.kept)
    kept = np.zeros(len(lines), bool)
    kept[idx] = True
    dropped = lines[~kept].tolist()
    d, lines = d[idx], lines[idx]
    q, acc, gyr, mag = d[:, 1:5], f["acc"], f["gyr"], f["mag"]
    norm = np.linalg.norm(q, axis=1)
    valid = np.isfinite(norm) & (np.abs(norm - 1.0) <= _NORM_TOL)
    if not valid.any():
        raise ValueError(f"RepoIMU {path}: no valid (unit, finite) Vicon quaternion")
    masked = lines[~valid].tolist()
    if masked:
        log.warning("RepoIMU %s: %d truth row(s) masked (|q| != 1 or not a number), lines %s%s",
                    path.name, len(masked), masked[:10], " ..." if len(masked) > 10 else "")
    qn = np.where(valid[:, None], q / np.where(valid, norm, 1.0)[:, None], 0.0)
    idx = np.maximum.accumulate(np.where(valid, np.arange(len(q)), -1))
    idx[idx < 0] = int(np.flatnonzero(valid)[0])
    qn = qn[idx]

    check = _frame_check(t, qn, valid, gyr, acc)
    up = check.get("world_up_from_acc", [0.0, 0.0, 0.0])
    body_is_imu = check.get("imu_to_truth_body_deg", 180.0) < 10.0
    z_up = up[2] > np.cos(np.radians(10.0))
    if nav == "auto":
        nav_frame = "ENU" if (z_up and body_is_imu) else "repoimu_vicon"
    elif nav == "vicon":
        nav_frame = "repoimu_vicon"
    else:
        raise ValueError(f"repoimu: nav={nav!r}; expected auto or vicon")
    imu = ImuData(t, gyr, acc, mag, frame=BODY_FRAME, mag_unit="normalised", mask=imu_mask,
                  mag_mask=rep.field_masks.get("mag"))
    truth = OrientationTrack(t, qn, frame=nav_frame, valid=valid, name="truth")
    d_t = np.diff(t)
    # initial rest (s): first 0.1 s mean of |gyr| above 0.1 rad/s, minus 0.5 s (as for BROAD)
    from .broad import _rest_duration

    rest_s = _rest_duration(t, gyr, np.zeros(len(t), bool), 1.0 / float(np.median(d_t)))
    meta = {
        "rest_s": rest_s,
        "rest_mask": rest_mask(t, rest_s),
        "dataset": "repoimu",
        "file": str(path),
        "masked_rows": masked,
        "unparsable_rows": unparsable,
        "dropped_rows": dropped,
        "repairs": {"imu": rep.as_dict()},
        "unit_warnings": check_units(str(path), imu.gyr, imu.acc, None, t=imu.t),
        "body_frame": BODY_FRAME,
        "nav_frame": nav_frame,
        "truth_body_is_imu": bool(body_is_imu),
        "heading_observable": False,
        "frame_check": check,
        "time_steps_s": {"median": float(np.median(d_t)), "min": float(d_t.min()), "max": float(d_t.max()),
                         "irregular": int((np.abs(d_t - np.median(d_t)) > 0.2 * np.median(d_t)).sum())},
        "mag_unit": "normalised",
        "licence": "none stated; cite Szczęsna et al., ICCVG 2016",
    }
    return [Sequence(imu=imu, name=path.stem, nav_frame=nav_frame, truth=truth, meta=meta)]
