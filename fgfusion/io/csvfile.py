"""A generic IMU CSV reader (dataset kind ``csv:FILE[:columns=...,time=...,gyr=...,acc=...,mag=...]``).

The file has one header line naming the columns (``#`` before it is allowed, as in EuRoC) and one
sample per line, separated by ``,``, ``;``, a tab or spaces (detected). Without ``columns`` the
header is recognised (and the mapping chosen is logged and kept in ``meta["columns"]``):

* time: ``time``, ``timestamp``, ``t``, ``stamp`` (with an optional unit: ``Time (s)``, ``#timestamp [ns]``);
* gyro: ``gx``, ``gyr_x``, ``gyro_x``, ``Gyroscope X (deg/s)``, ``wx``, ``w_x``, ``omega_x``, EuRoC's
  ``w_RS_S_x [rad s^-1]``;
* accelerometer: ``ax``, ``acc_x``, ``accel_x``, ``Accelerometer X (g)``, EuRoC's ``a_RS_S_x [m s^-2]``;
* magnetometer (optional): ``mx``, ``mag_x``, ``Magnetometer X (uT)``, ``bx``.

``columns`` gives the map explicitly: header names or 0-based indices joined by ``+`` in the order
time, gyro x y z, accelerometer x y z[, magnetometer x y z] (Python: also a list, or a dict with keys
``t``, ``gyr``, ``acc``, ``mag``).

Units (``auto`` by default): from the header's unit (``(deg/s)``, ``[rad s^-1]``, ``(g)``,
``[m/s^2]``, ``(uT)``, ``[gauss]``, ``[ns]``, or as the name's last tokens: ``gx_dps``,
``gyro_x_rad_s``, ``acc_x_mps2``, ``acc_x_g``, ``mag_x_uT``, ``time_ns``) or else from the data
(time: the unit that makes the rate closest to 100 Hz; accelerometer: g when the median |acc| is
near 1; gyro: the unit under which its integrated rotation matches the accelerometer's tilt change,
:func:`fgfusion.io.repair.gyro_scale_from_motion` — a slow deg/s log has rad/s magnitudes — and
by its magnitude only when the log is too still to tell; magnetometer: by the magnitude of the
earth's field), said in the log (a warning, so the CLI shows it, unless columns and
units were all given) and in ``meta["units"]``. ``time=s|ms|us|ns``,
``gyr=rad/s|deg/s``, ``acc=m/s2|g``, ``mag=uT|T|gauss|normalised`` override; the data are then
checked against them (:func:`fgfusion.io.repair.check_units` warns, e.g. about a deg/s gyro read as
rad/s) and the warnings kept in ``meta["unit_warnings"]``.

Rows that do not parse (a cell that is not a number, too few or too many cells) become non-finite
samples and go through :func:`fgfusion.io.repair.repair_imu` (``on_invalid``), like NaN cells, with
their line numbers. An empty cell is a value not logged (NaN, not a malformed row): a magnetometer
logged slower than the gyro leaves its cells empty between its samples, and is resampled and
marked not measured there (``ImuData.mag_mask``) without touching the gyro and accelerometer. Frames: body ``frame`` (default ``"csv_imu"``), navigation frame ``nav``
(default ``"ENU"``); no truth. ``meta["rest_s"]``: the initial rest, detected
(:func:`fgfusion.calibration.detect_rest`) unless ``rest_s`` is given.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..rest import rest_mask
from ..sequence_setup import G  # standard gravity, defined once
from ..types import ImuData, Sequence
from .repair import check_on_invalid, check_units, gyro_scale_from_motion, repair_imu

__all__ = ["load", "read_header", "recognise_columns"]

log = logging.getLogger(__name__)

_ROLE_PATTERNS = {
    "gyr": re.compile(r"^(?:gyr|gyro|gyros|gyroscope|angvel|angularvelocity|omega|w|g|wrss)([xyz])$"),
    "acc": re.compile(r"^(?:acc|accel|accelerometer|acceleration|linacc|linearacceleration|a|arss)([xyz])$"),
    "mag": re.compile(r"^(?:mag|magn|magnetometer|magneticfield|compass|m|b)([xyz])$"),
}
_TIME_NAMES = {"t", "time", "times", "timestamp", "timestamps", "stamp", "timesec", "sec", "secs", "seconds"}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_GYR_UNITS = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
_ACC_UNITS = {"m/s2": 1.0, "g": G}
_MAG_UNITS = {"uT": 1.0, "T": 1e6, "gauss": 100.0, "normalised": 1.0}


# units written as the name's last tokens (``gx_dps``, ``gyro_x_rad_s``, ``acc_x_mps2``, ``mag_x_uT``,
# ``time_ns``): the tokens joined -> the unit text _unit_of reads
_SUFFIX_UNITS = {"dps": "deg/s", "degs": "deg/s", "degps": "deg/s", "degsec": "deg/s", "rads": "rad/s",
                 "radps": "rad/s", "radsec": "rad/s", "mps2": "m/s2", "ms2": "m/s2", "mss": "m/s2", "g": "g",
                 "ut": "uT", "gauss": "gauss", "s": "s", "ms": "ms", "us": "us", "ns": "ns"}


def _norm_name(cell: str) -> tuple[str, str]:
    """(name without unit and separators, lower case; the unit text in () or [] or '')."""
    s = cell.strip().lstrip("#").strip()
    unit = ""
    m = re.search(r"[\(\[]([^\)\]]*)[\)\]]", s)
    if m:
        unit = m.group(1).strip()
        s = s[:m.start()] + s[m.end():]
    return re.sub(r"[^0-9a-z]", "", s.lower()), unit


def _suffix_unit(cell: str) -> list[tuple[str, str]]:
    """(name, unit) readings of a cell whose last one or two ``_``/space tokens are a unit."""
    tokens = [x for x in re.split(r"[_\s]+", cell.strip().lstrip("#").strip().lower()) if x]
    out = []
    for k in (2, 1):
        if len(tokens) > k and "".join(tokens[-k:]) in _SUFFIX_UNITS:
            out.append((re.sub(r"[^0-9a-z]", "", "".join(tokens[:-k])), _SUFFIX_UNITS["".join(tokens[-k:])]))
    return out


def _unit_of(text: str, role: str) -> str | None:
    u = text.lower().replace(" ", "").replace("µ", "u").replace("°", "deg").replace("^", "")
    if not u:
        return None
    if role == "t":
        return {"s": "s", "sec": "s", "ms": "ms", "us": "us", "ns": "ns"}.get(u)
    if role == "gyr":
        if u in ("deg/s", "dps", "degs-1", "deg/sec"):
            return "deg/s"
        if u in ("rad/s", "rads-1", "rad/sec"):
            return "rad/s"
    if role == "acc":
        if u == "g":
            return "g"
        if u in ("m/s2", "ms-2", "m/s/s", "m/ss"):
            return "m/s2"
    if role == "mag":
        return {"ut": "uT", "microtesla": "uT", "t": "T", "tesla": "T", "gauss": "gauss", "ga": "gauss",
                "normalised": "normalised", "normalized": "normalised", "au": "normalised"}.get(u)
    return None


def recognise_columns(header: list[str]) -> tuple[dict, dict]:
    """Header cells -> ({"t": i, "gyr": [i, j, k], "acc": [...], "mag": [...] or absent},
    {role: unit hint or None}). Raises ``ValueError`` when time, gyro or accelerometer is missing."""
    names = [_norm_name(c) for c in header]
    found: dict[str, dict[str, int]] = {"gyr": {}, "acc": {}, "mag": {}}
    hints: dict[str, str | None] = {}
    t_idx = None
    def is_time(n):
        return n in _TIME_NAMES or n.startswith("timestamp")

    for i, (n, unit) in enumerate(names):
        if not unit:
            # a unit as the last tokens (gx_dps, time_ns) when the rest of the name is a known column
            for name, u in _suffix_unit(header[i]):
                if is_time(name) or any(p.match(name) for p in _ROLE_PATTERNS.values()):
                    n, unit = name, u
                    break
        if t_idx is None and is_time(n):
            t_idx = i
            hints["t"] = _unit_of(unit, "t")
            continue
        for role, pat in _ROLE_PATTERNS.items():
            m = pat.match(n)
            if m and m.group(1) not in found[role]:
                found[role][m.group(1)] = i
                hints.setdefault(role, _unit_of(unit, role))
                break
    missing = []
    if t_idx is None:
        missing.append("time")
    for role in ("gyr", "acc"):
        if len(found[role]) != 3:
            missing.append(f"{role} x/y/z")
    if missing:
        raise ValueError(f"header {header!r}: no column recognised for {', '.join(missing)}; "
                         "name them with columns=TIME+GX+GY+GZ+AX+AY+AZ[+MX+MY+MZ]")
    out = {"t": t_idx, "gyr": [found["gyr"][a] for a in "xyz"], "acc": [found["acc"][a] for a in "xyz"]}
    if len(found["mag"]) == 3:
        out["mag"] = [found["mag"][a] for a in "xyz"]
    return out, hints


def _explicit_columns(columns, header: list[str] | None, ncols: int, path: Path) -> dict:
    if isinstance(columns, dict):
        spec = {k: columns[k] for k in ("t", "gyr", "acc", "mag") if k in columns}
        flat = [spec["t"], *spec["gyr"], *spec["acc"], *spec.get("mag", [])]
    else:
        flat = columns.split("+") if isinstance(columns, str) else list(columns)
    if len(flat) not in (7, 10):
        raise ValueError(f"{path}: columns={columns!r} names {len(flat)} columns; expected 7 (time, gyro xyz, "
                         "acc xyz) or 10 (+ mag xyz) joined by '+'")
    idx = []
    for c in flat:
        s = str(c).strip()
        if s.lstrip("-").isdigit():
            i = int(s)
        elif header is not None and s in [h.strip().lstrip("#").strip() for h in header]:
            i = [h.strip().lstrip("#").strip() for h in header].index(s)
        else:
            raise ValueError(f"{path}: columns: {s!r} is neither a column index nor a header name "
                             f"(header: {header})")
        if not 0 <= i < ncols:
            raise ValueError(f"{path}: columns: index {i} out of range (the file has {ncols} columns)")
        idx.append(i)
    out = {"t": idx[0], "gyr": idx[1:4], "acc": idx[4:7]}
    if len(idx) == 10:
        out["mag"] = idx[7:10]
    return out


def _sniff_delimiter(line: str) -> str | None:
    for d in (",", ";", "\t"):
        if d in line:
            return d
    return None  # whitespace


def read_header(path) -> tuple[list[str] | None, str | None]:
    """(header cells or None when the first line is numeric, delimiter or None for whitespace)."""
    path = Path(path)
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for raw in fh:
            s = raw.strip()
            if s:
                break
        else:
            raise ValueError(f"{path}: empty file")
    delim = _sniff_delimiter(s)
    cells = [c for c in (s.split(delim) if delim else s.split())]
    try:
        [float(c) for c in cells]
        return None, delim
    except ValueError:
        return cells, delim


def _choose_time_unit(raw_t: np.ndarray) -> str:
    d = np.diff(raw_t[np.isfinite(raw_t)])
    d = d[d > 0]
    if d.size == 0:
        return "s"
    med = float(np.median(d))
    # the unit that makes the rate closest to 100 Hz (IMUs log at 10 Hz .. 10 kHz)
    return min(_TIME_UNITS, key=lambda u: abs(np.log10(1.0 / (med * _TIME_UNITS[u])) - 2.0))


def _pick_unit(given: str, hint: str | None, table: dict, what: str, path: Path, data_guess) -> tuple[str, str]:
    if given != "auto":
        if given not in table:
            raise ValueError(f"{path}: {what}={given!r}; expected auto or one of {', '.join(table)}")
        return given, "given"
    if hint:
        return hint, "header"
    return data_guess(), "data"


def load(path, *, columns=None, time: str = "auto", gyr: str = "auto", acc: str = "auto", mag: str = "auto",
         nav: str = "ENU", frame: str = "csv_imu", on_invalid: str = "mask", max_mask_s: float = 0.25,
         rest_s: float | None = None) -> list[Sequence]:
    """``csv:FILE`` — see the module docstring."""
    path = Path(path)
    check_on_invalid(on_invalid)
    if not path.is_file():
        raise FileNotFoundError(f"CSV file not found: {path}")
    header, delim = read_header(path)
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        lines = fh.read().splitlines()
    cells_rows: list[list[str]] = []
    linenos: list[int] = []
    started = header is None
    for k, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if not started:
            started = True  # the header line
            continue
        if s.startswith("#"):
            continue
        cells_rows.append(s.split(delim) if delim else s.split())
        linenos.append(k)
    if not cells_rows:
        raise ValueError(f"{path}: no data rows after the header")
    ncols = len(header) if header is not None else len(cells_rows[0])
    hints: dict = {}
    if columns is not None:
        cmap = _explicit_columns(columns, header, ncols, path)
        how = "given"
    elif header is not None:
        try:
            cmap, hints = recognise_columns(header)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        how = "recognised from the header"
    else:
        raise ValueError(f"{path}: no header line; name the columns with columns=T+GX+GY+GZ+AX+AY+AZ[+MX+MY+MZ] "
                         "(0-based indices)")
    want = [cmap["t"], *cmap["gyr"], *cmap["acc"], *cmap.get("mag", [])]
    # parse: a row with the wrong cell count or a cell that is not a number becomes NaN (repaired
    # or refused by repair_imu, with its line number)
    data = np.full((len(cells_rows), len(want)), np.nan)
    t_int: list[int | None] = []
    malformed: list[int] = []
    for r, cells in enumerate(cells_rows):
        if len(cells) != ncols:
            malformed.append(linenos[r])
            t_int.append(None)
            continue
        tc = cells[want[0]].strip()
        t_int.append(int(tc) if tc.lstrip("-").isdigit() else None)
        for j, c in enumerate(want):
            cell = cells[c].strip()
            if not cell:
                continue  # an empty cell is a value not logged (a slower magnetometer): NaN, not malformed
            try:
                data[r, j] = float(cell)
            except ValueError:
                if linenos[r] not in malformed:
                    malformed.append(linenos[r])
    if malformed:
        if on_invalid == "error":
            raise ValueError(f"{path}:{malformed[0]}: expected {ncols} numeric cells like the header, got "
                             f"{lines[malformed[0] - 1][:80]!r}")
        log.warning("%s: %d malformed row(s) (wrong cell count or not a number), lines %s%s; treated as invalid",
                    path, len(malformed), malformed[:10], " ..." if len(malformed) > 10 else "")
    raw_t = data[:, 0]
    t_unit, t_how = _pick_unit(time, hints.get("t"), _TIME_UNITS, "time", path, lambda: _choose_time_unit(raw_t))
    if t_unit != "s" and all(v is not None for v in t_int):
        # integer stamps (EuRoC's ns): exact split into seconds and the remainder
        per_s = int(round(1.0 / _TIME_UNITS[t_unit]))
        ti = np.asarray(t_int, dtype=np.int64)
        t = (ti // per_s).astype(np.float64) + (ti % per_s) / per_s
    else:
        t = raw_t * _TIME_UNITS[t_unit]
    g_raw, a_raw = data[:, 1:4], data[:, 4:7]
    m_raw = data[:, 7:10] if "mag" in cmap else None

    def acc_guess():
        an = np.linalg.norm(a_raw[np.isfinite(a_raw).all(axis=1)], axis=1)
        return "g" if an.size and 0.5 < float(np.median(an)) < 2.0 else "m/s2"

    def gyr_guess():
        # the motion decides (the gyro's rotation against the accelerometer's tilt change): a slow
        # deg/s log has the magnitudes of a rad/s one; only a still log falls back to the magnitude
        motion = gyro_scale_from_motion(t, g_raw, a_raw * _ACC_UNITS[a_unit])
        if motion is not None:
            return "deg/s" if motion["scale"] == "deg/s read as rad/s" else "rad/s"
        gn = np.linalg.norm(g_raw[np.isfinite(g_raw).all(axis=1)], axis=1)
        unit = "deg/s" if gn.size and float(np.percentile(gn, 99)) > 35.0 else "rad/s"
        log.warning("%s: the gyro's unit is not decidable from the motion (too little tilt change); %s by its "
                    "magnitude — pass gyr=deg/s or gyr=rad/s", path, unit)
        return unit

    def mag_guess():
        mn = np.linalg.norm(m_raw[np.isfinite(m_raw).all(axis=1)], axis=1)
        med = float(np.median(mn)) if mn.size else 50.0
        if 0.9 <= med <= 1.1:
            return "normalised"
        if 0.1 < med < 0.9:
            return "gauss"
        if med < 1e-3:
            return "T"
        return "uT"

    a_unit, a_how = _pick_unit(acc, hints.get("acc"), _ACC_UNITS, "acc", path, acc_guess)
    g_unit, g_how = _pick_unit(gyr, hints.get("gyr"), _GYR_UNITS, "gyr", path, gyr_guess)
    units = {"time": f"{t_unit} ({t_how})", "gyr": f"{g_unit} ({g_how})", "acc": f"{a_unit} ({a_how})"}
    mag_si, mag_unit = None, "uT"
    if m_raw is not None:
        m_unit, m_how = _pick_unit(mag, hints.get("mag"), _MAG_UNITS, "mag", path, mag_guess)
        units["mag"] = f"{m_unit} ({m_how})"
        mag_si = m_raw * _MAG_UNITS[m_unit]
        mag_unit = "normalised" if m_unit == "normalised" else "uT"
    gyr_si, acc_si = g_raw * _GYR_UNITS[g_unit], a_raw * _ACC_UNITS[a_unit]
    named = header if header is not None else [str(i) for i in range(ncols)]
    mapping = {"t": named[cmap["t"]], "gyr": [named[i] for i in cmap["gyr"]],
               "acc": [named[i] for i in cmap["acc"]]}
    if "mag" in cmap:
        mapping["mag"] = [named[i] for i in cmap["mag"]]
    # a mapping the reader chose itself is said where the user sees it (the CLI shows warnings)
    (log.info if how == "given" and all(v.endswith("(given)") for v in units.values()) else log.warning)(
        "%s: columns %s (%s); units %s", path, mapping, how, units)
    t, f, mask, rep = repair_imu(str(path), t, {"gyr": gyr_si, "acc": acc_si, "mag": mag_si},
                                 on_invalid=on_invalid, rows=np.asarray(linenos), row_word="line",
                                 max_mask_s=max_mask_s)
    warnings = check_units(str(path), f["gyr"], f["acc"], f["mag"], mag_unit, t=t)
    imu = ImuData(t, f["gyr"], f["acc"], f["mag"], frame=frame, mag_unit=mag_unit, mask=mask,
                  mag_mask=rep.field_masks.get("mag"))
    # the initial rest (characterisation window of the filters and the smoother): detected
    from ..rest import detect_rest

    rest = float(rest_s) if rest_s is not None else detect_rest(imu)
    meta = {"rest_s": rest, "rest_mask": rest_mask(imu.t, rest), "dataset": "csv", "file": str(path), "columns": mapping, "columns_how": how, "units": units,
            "unit_warnings": warnings, "repairs": {"imu": rep.as_dict()}, "malformed_lines": malformed[:10],
            "malformed": len(malformed), "body_frame": frame, "nav_frame": nav, "mag_unit": mag_unit,
            "sampling_rate_hz": imu.rate_hz, "heading_observable": imu.mag is not None}
    return [Sequence(imu=imu, name=path.stem, nav_frame=nav, meta=meta)]
