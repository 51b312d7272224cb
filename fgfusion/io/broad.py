"""BROAD (Laidig, Caruso, Cereatti, Seel 2021): one trial file or a folder of trials, HDF5 or MAT.

Frames and units of the sequences produced:

* navigation frame ``"ENU"`` — the optical reference's earth frame (the files' ``opt_quat`` is
  "wrt. ENU reference frame");
* body frame ``"broad_imu"`` — the IMU's own sensor frame (myon aktos-t); the reference is already
  expressed for it (IMU and markers rigidly attached, aligned by the authors);
* ``imu.gyr`` rad/s, ``imu.acc`` m/s² (specific force, +g along the body's up axis at rest),
  ``imu.mag`` µT; ``t = k / sampling_rate`` s (285.714 Hz).

Truth: ``opt_quat`` (w, x, y, z). Where the motion capture lost the markers the file holds NaN;
those samples get ``truth.valid = False`` and a finite placeholder (the previous valid
quaternion; the first valid one for a leading gap) because ``OrientationTrack`` needs finite
values. The count is logged and kept in ``meta["truth_invalid"]``.

Metadata (``Sequence.meta``):

* ``score_mask`` (N,) bool — BROAD's ``movement``: the benchmark scores only these samples (the
  initial rest and the breaks are excluded), NaN truth left out (via ``truth.valid``);
* ``groups`` — the trial's groups from ``trials.json`` next to the files (``all_trials``,
  ``undisturbed`` / ``disturbed``, ``rotation`` / ``translation`` / ``combined``, ``slow`` /
  ``fast``, ``no_breaks`` / ``with_breaks``, ``tapping``, ``vibration``, ``stationary_magnet``,
  ``attached_magnet``, …); ``description`` from the same file;
* ``rest_s`` — duration of the initial rest (s): the earlier of the first ``movement`` sample and
  the first gyro activity (0.1 s mean of ``|gyr|`` above 0.1 rad/s), minus a 0.5 s margin;
  ``rest_mask`` (N,) bool marks the first ``rest_s`` seconds (rest.rest_mask: the end included);
* ``sampling_rate_hz``, ``file``, ``format`` ("hdf5" | "mat"), ``info`` (the file's own text),
  ``body_frame``, ``nav_frame``, ``licence``, ``sensor``, ``mag_unit``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..rest import rest_mask
from ..types import ImuData, OrientationTrack, Sequence
from .repair import check_on_invalid, check_units, repair_imu

__all__ = ["load", "load_trial", "read_trials_json", "BODY_FRAME", "NAV_FRAME"]

log = logging.getLogger(__name__)

BODY_FRAME = "broad_imu"
NAV_FRAME = "ENU"
_FIELDS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement", "sampling_rate")
_SUFFIXES = (".hdf5", ".h5", ".mat")


def _read_hdf5(path: Path) -> dict:
    import h5py

    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"BROAD file {path}: cannot be read as HDF5 ({exc}); truncated or not HDF5?") from None
    with fh:
        out = {}
        for key in _FIELDS[:5] + ("opt_pos",):
            if key in fh:
                try:
                    out[key] = fh[key][()]
                except OSError as exc:
                    raise ValueError(f"BROAD file {path}: dataset {key!r} is unreadable ({exc}); "
                                     "the file looks truncated") from None
        if "sampling_rate" in fh.attrs:
            out["sampling_rate"] = float(fh.attrs["sampling_rate"])
        elif "sampling_rate" in fh:
            out["sampling_rate"] = float(np.asarray(fh["sampling_rate"][()]).ravel()[0])
        info = fh.attrs.get("info")
        out["info"] = info.decode() if isinstance(info, bytes) else (str(info) if info is not None else "")
    return out


def _read_mat(path: Path) -> dict:
    import scipy.io as sio

    try:
        m = sio.loadmat(path)
    except Exception as exc:  # scipy raises several types on damaged files
        raise ValueError(f"BROAD file {path}: cannot be read as a MATLAB file ({type(exc).__name__}: {exc}); "
                         "truncated or not a .mat?") from None
    out = {k: m[k] for k in _FIELDS[:5] + ("opt_pos",) if k in m}
    if "sampling_rate" in m:
        out["sampling_rate"] = float(np.asarray(m["sampling_rate"]).ravel()[0])
    if "info" in m:
        info = np.asarray(m["info"]).ravel()
        out["info"] = str(info[0]) if info.size else ""
    return out


def read_trials_json(folder: Path) -> dict | None:
    f = Path(folder) / "trials.json"
    if not f.is_file():
        return None
    try:
        data = json.loads(f.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{f}: not valid JSON ({exc})") from None
    if "trials" not in data:
        raise ValueError(f"{f}: expected a 'trials' object (trial name -> description, groups)")
    return data


def _fill_invalid(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Previous valid quaternion at invalid rows (the first valid one before it)."""
    idx = np.where(valid, np.arange(len(q)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.flatnonzero(valid)[0])
    idx[idx < 0] = first
    return q[idx]


def _rest_duration(t: np.ndarray, gyr: np.ndarray, movement: np.ndarray, rate: float) -> float:
    """End of the initial rest (s): earlier of the movement start and the first gyro activity,
    minus a 0.5 s margin (some trials move a little before the movement mask starts)."""
    candidates = []
    if movement.any():
        candidates.append(t[int(np.argmax(movement))])
    w = max(1, int(round(0.1 * rate)))
    gn = np.convolve(np.linalg.norm(gyr, axis=1), np.ones(w) / w, mode="same")
    active = gn > 0.1
    if active.any():
        candidates.append(t[int(np.argmax(active))])
    if not candidates:
        return float(t[-1] - t[0])
    return max(0.0, float(min(candidates) - t[0]) - 0.5)


def load_trial(path, *, trials_info: dict | None = None, on_invalid: str = "mask",
               max_mask_s: float = 0.25) -> Sequence:
    """One BROAD trial file (``.hdf5`` or ``.mat``) -> Sequence (see the module docstring).
    ``on_invalid``: non-finite IMU samples masked (default), dropped or refused
    (:mod:`fgfusion.io.repair`; counts in ``meta["repairs"]``)."""
    path = Path(path)
    check_on_invalid(on_invalid)
    if not path.is_file():
        raise FileNotFoundError(f"BROAD trial file not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".hdf5", ".h5"):
        raw, fmt = _read_hdf5(path), "hdf5"
    elif suffix == ".mat":
        raw, fmt = _read_mat(path), "mat"
    else:
        raise ValueError(f"BROAD file {path}: expected a .hdf5 or .mat trial file")
    missing = [k for k in _FIELDS if k not in raw]
    if missing:
        raise ValueError(f"BROAD file {path}: missing field(s) {', '.join(missing)}; expected "
                         f"{', '.join(_FIELDS)} (is this a BROAD trial?)")
    n = None
    arrays = {}
    for key, width in (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4)):
        a = np.ascontiguousarray(np.asarray(raw[key], dtype=np.float64))
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"BROAD file {path}: {key} has shape {a.shape}, expected (N, {width})")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise ValueError(f"BROAD file {path}: {key} has {a.shape[0]} rows, imu_gyr has {n} "
                             "(truncated file?)")
        arrays[key] = a
    movement = np.asarray(raw["movement"]).squeeze()
    if movement.ndim == 0:
        movement = movement.reshape(1)
    if movement.shape != (n,):
        raise ValueError(f"BROAD file {path}: movement has shape {np.asarray(raw['movement']).shape}, "
                         f"expected ({n},) to match imu_gyr")
    movement = movement.astype(bool)
    rate = float(raw["sampling_rate"])
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"BROAD file {path}: sampling_rate {rate!r} is not a positive number")
    t = np.arange(n, dtype=np.float64) / rate
    # non-finite IMU samples: bridged (mask), dropped or refused, counted (fgfusion.io.repair)
    t, f, imu_mask, rep = repair_imu(f"BROAD file {path}", t, {"imu_gyr": arrays["imu_gyr"], "imu_acc":
                                     arrays["imu_acc"], "imu_mag": arrays["imu_mag"]},
                                     on_invalid=on_invalid, row_word="sample", max_mask_s=max_mask_s)
    if rep.kept.shape[0] != n:  # on_invalid=drop removed samples: the truth and movement follow
        arrays["opt_quat"] = arrays["opt_quat"][rep.kept]
        movement = movement[rep.kept]
        if "opt_pos" in raw:
            raw["opt_pos"] = np.asarray(raw["opt_pos"])[rep.kept]
        n = t.shape[0]
    arrays.update(f)
    q = arrays["opt_quat"]
    norm = np.linalg.norm(q, axis=1)
    valid = np.isfinite(norm) & (np.abs(norm - 1.0) < 1e-3)
    if not valid.any():
        raise ValueError(f"BROAD file {path}: opt_quat has no valid (finite, unit) sample")
    nan_rows = int((~np.isfinite(norm)).sum())
    odd_rows = int((np.isfinite(norm) & ~valid).sum())
    if odd_rows:
        log.warning("BROAD %s: %d opt_quat rows with |q| far from 1 marked invalid", path.name, odd_rows)
    qn = np.where(valid[:, None], q / np.where(valid, norm, 1.0)[:, None], 0.0)
    qn = _fill_invalid(qn, valid)
    if nan_rows:
        log.info("BROAD %s: %d of %d truth samples are NaN (tracking lost), marked invalid",
                 path.name, nan_rows, n)

    name = path.stem
    groups: list[str] = ["all_trials"]
    description = ""
    if trials_info is None:
        trials_info = read_trials_json(path.parent)
    if trials_info is not None:
        entry = trials_info["trials"].get(name)
        if entry is None:
            log.warning("BROAD %s: trial not listed in trials.json; groups = ['all_trials']", name)
        else:
            groups = list(entry.get("groups", groups))
            description = entry.get("description", "")
    else:
        log.warning("BROAD %s: no trials.json next to the file; groups = ['all_trials']", name)

    rest_s = _rest_duration(t, arrays["imu_gyr"], movement, rate)
    imu = ImuData(t, arrays["imu_gyr"], arrays["imu_acc"], arrays["imu_mag"], frame=BODY_FRAME, mag_unit="uT",
                  mask=imu_mask, mag_mask=rep.field_masks.get("imu_mag"))
    truth = OrientationTrack(t, qn, frame=NAV_FRAME, valid=valid, name=f"{name}:truth")
    if "opt_pos" in raw:
        pos = np.asarray(raw["opt_pos"], dtype=np.float64)
        if pos.shape == (n, 3):
            truth.extras["position"] = pos
    meta = {
        "score_mask": movement,
        "groups": groups,
        "description": description,
        "rest_s": rest_s,
        "rest_mask": rest_mask(t, rest_s),
        "sampling_rate_hz": rate,
        "file": str(path),
        "format": fmt,
        "info": raw.get("info", ""),
        "truth_invalid": int((~valid).sum()),
        "body_frame": BODY_FRAME,
        "nav_frame": NAV_FRAME,
        "mag_unit": "uT",
        "sensor": "myon aktos-t; reference: OptiTrack (8 Flex13)",
        "licence": "CC BY 4.0 (Laidig et al., Data 6(7):72, 2021)",
        "dataset": "broad",
        "repairs": {"imu": rep.as_dict()},
        "unit_warnings": check_units(f"BROAD file {path}", imu.gyr, imu.acc, imu.mag, "uT", t=imu.t),
    }
    return Sequence(imu=imu, name=name, nav_frame=NAV_FRAME, truth=truth, meta=meta)


def _select(files: list[Path], trials) -> list[Path]:
    """``trials``: None (all), an int, "1-5", "01+07+24", a name prefix, or a list of those."""
    if trials is None:
        return files
    items = trials if isinstance(trials, list | tuple) else str(trials).replace("+", " ").split()
    wanted_nums: set[int] = set()
    names: list[str] = []
    for it in items:
        s = str(it).strip()
        if "-" in s and all(p.isdigit() for p in s.split("-", 1)):
            a, b = (int(p) for p in s.split("-", 1))
            wanted_nums.update(range(a, b + 1))
        elif s.isdigit():
            wanted_nums.add(int(s))
        else:
            names.append(s)
    out = []
    for f in files:
        head = f.stem.split("_", 1)[0]
        if (head.isdigit() and int(head) in wanted_nums) or any(f.stem.startswith(n) for n in names):
            out.append(f)
    if not out:
        raise ValueError(f"BROAD: trials={trials!r} matches none of {', '.join(f.stem for f in files)}")
    return out


def load(path, *, trials=None, on_invalid: str = "mask", max_mask_s: float = 0.25) -> list[Sequence]:
    """``broad:PATH`` — a trial file, or a folder of ``NN_*.hdf5`` / ``NN_*.mat`` trials (with
    ``trials.json``). ``trials`` selects some: ``1-5``, ``01+07+24`` or a name prefix. When a trial
    exists in both formats, the HDF5 file is used (logged)."""
    path = Path(path)
    if path.is_file():
        return [load_trial(path, on_invalid=on_invalid, max_mask_s=max_mask_s)]
    if not path.exists():
        raise FileNotFoundError(f"BROAD path not found: {path} (expected a trial file or a folder of trials)")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in _SUFFIXES and p.is_file())
    if not files:
        raise ValueError(f"BROAD folder {path}: no .hdf5 or .mat trial files in it")
    by_name: dict[str, Path] = {}
    for f in files:
        if f.stem in by_name:
            keep = f if f.suffix.lower() != ".mat" else by_name[f.stem]
            log.info("BROAD %s in two formats; using %s", f.stem, keep.name)
            by_name[f.stem] = keep
        else:
            by_name[f.stem] = f
    files = _select(sorted(by_name.values(), key=lambda p: p.stem), trials)
    info = read_trials_json(path)
    if info is None:
        log.warning("BROAD folder %s: no trials.json; every trial's groups = ['all_trials']", path)
    return [load_trial(f, trials_info=info if info is not None else {"trials": {}}, on_invalid=on_invalid,
                       max_mask_s=max_mask_s) for f in files]


def read_reference_results(path) -> tuple[list[str], dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """BROAD's own grid results (``reference_results/results_<method>.mat`` of its example code):
    ``(param_names, param_values, grids)`` with ``grids[metric][trial]`` an array shaped like the
    grid (one axis per parameter, in ``param_names`` order) for the metrics ``total_rmse_deg``,
    ``heading_rmse_deg`` and ``inclination_rmse_deg``; trial names without the file's ``trial_``
    prefix (e.g. ``07_undisturbed_fast_rotation_B``)."""
    import scipy.io as sio

    ref = sio.loadmat(path, squeeze_me=True)
    for k in ("param_names", "param_values", "total_rmse_deg"):
        if k not in ref:
            raise ValueError(f"{path}: no {k!r}; expected a results_<method>.mat of BROAD's example code")
    names = [str(n) for n in np.atleast_1d(ref["param_names"])]
    values = {n: np.atleast_1d(np.asarray(ref["param_values"][n].item(), dtype=float)) for n in names}
    shape = tuple(len(values[n]) for n in names)
    grids: dict[str, dict[str, np.ndarray]] = {}
    for m in ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg"):
        grids[m] = {}
        for field in ref[m].dtype.names:
            arr = np.asarray(ref[m][field].item(), dtype=float).reshape(shape)
            grids[m][field[len("trial_"):] if field.startswith("trial_") else field] = arr
    return names, values, grids
