"""Loader of the logs ``fgfusion record`` writes (dataset kind ``inemo:FILE``).

The format is documented in :mod:`fgfusion.device.recorder` and ``docs/device.md``. The log
holds the board's integers as streamed; this loader converts them to SI with the scale factors
each session recorded (acc m/s² specific force, gyro rad/s, mag µT) and returns one
:class:`~fgfusion.types.Sequence` per file (``split_sessions=True``: one per session).

Time: ``imu.t`` is the board's crystal clock, ``index / rate_hz`` (the u16 counter unwrapped),
placed on the host clock per session by the median offset ``host_t − index / rate`` (a session
that would overlap the previous one — the board clock ran faster than the host's, as an emulator
at speed > 1 does — is moved after it, keeping the host-time pause; ``meta["session_time_shifts_s"]``),
and shifted so that the first sample is at 0 (``meta["t0_unix"]`` is the host time of t = 0).
Both time bases are kept: ``meta["host_t"]`` (host wall clock at read, s Unix),
``meta["counter"]``, ``meta["index"]``, ``meta["session"]`` per sample.

Body frame: ``body="sensor"`` (default) keeps the board's sensor axes as streamed
(``frame="inemo-sensor"``: x, y in the board plane, z out of the component side; level at rest
the accelerometer reads ≈ +g on z). ``body="frd"`` applies the on-board AHRS's remap
``(y, x, −z)`` (a proper rotation, 180° about (1,1,0)/√2) so that the axes are FRD like the
rest of the project (``frame="FRD"``). The navigation frame is NED.

Missing blocks (a mode without the magnetometer) give ``mag=None``; a recording without gyro or
accelerometer cannot be an :class:`ImuData` and raises ``ValueError``. A line cut by a crash
(the last one) and malformed lines are skipped and counted in ``meta["skipped_lines"]``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..types import ImuData, Sequence
from .repair import check_on_invalid, repair_imu

log = logging.getLogger(__name__)

# (y, x, -z): sensor axes -> FRD (its own inverse)
R_FRD_SENSOR = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
MAGIC = "#fgfusion-inemo-log"


def _num(text: str) -> float:
    return float(text) if text != "" else np.nan


def read_log(path: str | Path) -> dict:
    """Parse a log into plain arrays and records (no SI conversion): ``sessions`` {sid: info},
    ``rows`` (N, 15) float (session, index, counter, host_t, acc×3, gyr×3, mag×3, p, temp),
    ``gaps`` [(sid, first_missing, n, host_t)], ``events`` [(host_t, kind, text)], ``meta``."""
    path = Path(path)
    sessions: dict[int, dict] = {}
    rows: list[list[float]] = []
    gaps: list[tuple[int, int, int, float]] = []
    events: list[tuple[float, str, str]] = []
    metas: list[dict] = []
    skipped = 0
    seen_magic = False
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        text = f.read()
    lines = text.split("\n")
    if lines and lines[-1] != "":
        skipped += 1  # cut by a crash: no newline yet
    lines = lines[:-1]
    for ln, line in enumerate(lines, 1):
        line = line.rstrip("\r")
        if not line:
            continue
        try:
            if line.startswith("#"):
                if line.startswith(MAGIC):
                    seen_magic = True
                elif line.startswith("#meta "):
                    metas.append(json.loads(line[6:]))
                continue
            kind = line[0]
            if kind == "D":
                parts = line.split(",")
                if len(parts) != 16:
                    raise ValueError(f"expected 16 fields, got {len(parts)}")
                rows.append([_num(x) for x in parts[1:]])
            elif kind == "S":
                _, sid, host_t, info = line.split(",", 3)
                d = json.loads(info)
                d["host_t"] = float(host_t)
                sessions[int(sid)] = d
            elif kind == "G":
                _, sid, first, n, host_t = line.split(",")
                gaps.append((int(sid), int(first), int(n), float(host_t)))
            elif kind == "E":
                _, host_t, k, msg = line.split(",", 3)
                events.append((float(host_t), k, msg))
            else:
                raise ValueError(f"unknown record type {kind!r}")
        except (ValueError, json.JSONDecodeError) as exc:
            skipped += 1
            log.warning("%s:%d: skipped malformed line (%s)", path, ln, exc)
    if not seen_magic:
        raise ValueError(f"{path}: not an fgfusion iNEMO log (no {MAGIC!r} line)")
    arr = np.array(rows, dtype=float).reshape(-1, 15)
    return {"sessions": sessions, "rows": arr, "gaps": gaps, "events": events,
            "meta": metas[0] if metas else {}, "skipped_lines": skipped}


def _to_si(block: np.ndarray, factors) -> np.ndarray:
    return block * np.asarray(factors, dtype=float)


LINE_MAGIC = "#fgfusion-line-log"


def _repaired(path, t, gyr, acc, mag, on_invalid: str, max_mask_s: float):
    """The IMU arrays through :func:`fgfusion.io.repair.repair_imu` (sample indices name the rows):
    (ImuData pieces, the kept input indices, the report)."""
    t2, f, mask, rep = repair_imu(f"iNEMO log {path}", t, {"gyr": gyr, "acc": acc, "mag": mag},
                                  on_invalid=on_invalid, row_word="sample", max_mask_s=max_mask_s)
    return t2, f, mask, rep.kept, rep


def load_line_log(path: str | Path, *, on_invalid: str = "mask", max_mask_s: float = 0.25) -> list[Sequence]:
    """A log of ``fgfusion record --protocol line``: SI values in the device's own axes and
    clock; sessions (the device restarted) are placed one after the other on the host clock."""
    rows, events, skipped = [], [], 0
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        lines = f.read().split("\n")
    if lines and lines[-1] != "":
        skipped += 1
    for line in lines[:-1]:
        try:
            if line.startswith("L,"):
                parts = line.split(",")
                if len(parts) != 13:
                    raise ValueError(f"expected 13 fields, got {len(parts)}")
                rows.append([float(x) for x in parts[1:]])
            elif line.startswith("E,"):
                _, host_t, k, msg = line.split(",", 3)
                events.append((float(host_t), k, msg))
        except ValueError:
            skipped += 1
    if not rows:
        raise ValueError(f"{path}: the log holds no samples")
    a = np.array(rows)
    sid, t, host = a[:, 0].astype(int), a[:, 1].copy(), a[:, 2]
    ref = host[0]
    prev_end = prev_host = None
    for s in dict.fromkeys(sid):  # in order of appearance
        m = sid == s
        ts = t[m] - t[m][0] + (host[m][0] - ref)
        if prev_end is not None:
            ts = ts - ts[0] + prev_end + max(host[m][0] - prev_host, 1e-3)
        t[m] = ts
        prev_end, prev_host = ts[-1], host[m][-1]
    mag = a[:, 9:12]
    t, f, mask, kept, rep = _repaired(path, t, a[:, 3:6], a[:, 6:9], None if np.isnan(mag).all() else mag,
                                      on_invalid, max_mask_s)
    imu = ImuData(t - t[0], f["gyr"], f["acc"], f["mag"], frame="device", mask=mask,
                  mag_mask=rep.field_masks.get("mag"))
    meta = {"source": str(path), "protocol": "line", "units": {"acc": "m/s^2", "gyr": "rad/s", "mag": "uT"},
            "host_t": host[kept], "session": sid[kept], "events": events, "skipped_lines": skipped,
            "t0_unix": float(ref), "repairs": {"imu": rep.as_dict()},
            "rest_calibration": True}  # the thesis's protocol: the board characterised at its initial rest
    return [Sequence(imu=imu, name=Path(path).stem, nav_frame="NED", meta=meta)]


def load(path: str, *, body: str = "sensor", split_sessions: bool = False, on_invalid: str = "mask",
         max_mask_s: float = 0.25) -> list[Sequence]:
    """``inemo:LOG``. ``on_invalid``: see :mod:`fgfusion.io.repair` (counts in ``meta["repairs"]``)."""
    check_on_invalid(on_invalid)
    if body not in ("sensor", "frd"):
        raise ValueError(f"inemo log option body: expected 'sensor' or 'frd', got {body!r}")
    with open(path, encoding="utf-8", errors="replace") as f:
        head = f.read(64)
    if head.lstrip("\n").startswith(LINE_MAGIC):
        return load_line_log(path, on_invalid=on_invalid, max_mask_s=max_mask_s)
    d = read_log(path)
    rows, sessions = d["rows"], d["sessions"]
    if rows.shape[0] == 0:
        raise ValueError(f"{path}: the log holds no samples")
    sid = rows[:, 0].astype(int)
    unknown = sorted(set(sid) - set(sessions))
    if unknown:
        raise ValueError(f"{path}: samples of session(s) {unknown} without their S record")
    n = rows.shape[0]
    t = np.empty(n)
    acc = np.full((n, 3), np.nan)
    gyr = np.full((n, 3), np.nan)
    mag = np.full((n, 3), np.nan)
    rates = set()
    shifted = []
    ref = float(rows[0, 3])  # host times relative to this: float64 keeps µs at 1.8e9 s only barely
    prev_end = prev_host_end = None
    # sessions in the order they were recorded
    for s in sorted(sessions, key=lambda k: sessions[k]["host_t"]):
        info = sessions[s]
        m = sid == s
        if not m.any():
            continue
        mode, scale = info["mode"], info["scale"]
        rate = float(mode["rate_hz"])
        rates.add(rate)
        idx, host = rows[m, 1], rows[m, 3] - ref
        # crystal clock placed on the host clock: robust to USB/OS jitter of a few ms
        ts = np.median(host - idx / rate) + idx / rate
        if prev_end is not None and ts[0] <= prev_end:
            # the counter clock ran faster than the host's (an emulator at speed > 1): keep the
            # sessions in order, separated by the host-time pause
            new0 = prev_end + max(host[0] - prev_host_end, 1.0 / rate)
            shifted.append((int(s), float(new0 - ts[0])))
            ts = ts + (new0 - ts[0])
        t[m] = ts
        prev_end, prev_host_end = ts[-1], host[-1]
        if mode["acc"]:
            acc[m] = _to_si(rows[m, 4:7], scale["acc_m_s2_per_unit"])
        if mode["gyro"]:
            gyr[m] = _to_si(rows[m, 7:10] - np.asarray(scale.get("gyr_offset_units", (0, 0, 0))),
                            scale["gyr_rad_s_per_unit"])
        if mode["mag"]:
            mag[m] = _to_si(rows[m, 10:13], scale["mag_uT_per_unit"])
    if shifted:
        log.info("%s: sessions %s shifted later so they do not overlap (the board's clock ran faster "
                 "than the host's)", path, [s for s, _ in shifted])
    if np.isnan(gyr).any() or np.isnan(acc).any():
        i = int(np.flatnonzero(np.isnan(gyr).any(1) | np.isnan(acc).any(1))[0])
        raise ValueError(f"{path}: sample {i} (session {sid[i]}) has no gyro or no accelerometer "
                         "block; record with both enabled")
    has_mag = not np.isnan(mag).any()
    frame = "inemo-sensor"
    if body == "frd":
        acc, gyr = acc @ R_FRD_SENSOR.T, gyr @ R_FRD_SENSOR.T
        mag = mag @ R_FRD_SENSOR.T
        frame = "FRD"
    order = np.argsort(t, kind="stable")
    if not np.array_equal(order, np.arange(n)):
        # rows are written in arrival order, sessions one after the other: a disorder means the
        # file was concatenated or edited
        i = int(np.flatnonzero(order != np.arange(n))[0])
        raise ValueError(f"{path}: sample {i} is out of time order (sessions interleaved?); "
                         "load them one by one with split_sessions=true")
    t0 = float(t[0])
    base_meta = {
        "sensor": "iNEMO V2 (STEVAL-MKI062V2)", "source": str(path), "units": {
            "acc": "m/s^2", "gyr": "rad/s", "mag": "uT"}, "body_frame": frame,
        "rate_hz": sorted(rates)[0] if len(rates) == 1 else sorted(rates),
        "sessions": {int(k): v for k, v in sessions.items()}, "gaps": d["gaps"], "events": d["events"],
        "skipped_lines": d["skipped_lines"], "log_meta": d["meta"], "session_time_shifts_s": shifted,
        "rest_calibration": True,  # the thesis's protocol: the board characterised at its initial rest
        "pressure_raw": rows[:, 13], "temperature_raw": rows[:, 14],
    }

    def make(mask: np.ndarray, name: str) -> Sequence:
        sel = np.flatnonzero(mask)
        tt, f, imask, kept, rep = _repaired(path, t[sel], gyr[sel], acc[sel], mag[sel] if has_mag else None,
                                            on_invalid, max_mask_s)
        sel = sel[kept]
        imu = ImuData(tt - tt[0] if split_sessions else tt - t0, f["gyr"], f["acc"], f["mag"], frame=frame,
                      mask=imask, mag_mask=rep.field_masks.get("mag"))
        meta = dict(base_meta)
        meta.update({"t0_unix": ref + (float(tt[0]) if split_sessions else t0), "host_t": rows[sel, 3],
                     "counter": rows[sel, 2].astype(int), "index": rows[sel, 1].astype(np.int64),
                     "session": sid[sel], "repairs": {"imu": rep.as_dict()}})
        return Sequence(imu=imu, name=name, nav_frame="NED", meta=meta)

    stem = Path(path).stem
    if split_sessions:
        return [make(sid == s, f"{stem}-s{s}") for s in sorted(set(sid))]
    return [make(np.ones(n, bool), stem)]
