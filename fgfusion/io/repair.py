"""Repairs of real IMU logs, counted: the one place every loader sends its raw samples through.

Real logs have defects a strict reader would refuse: a few NaN samples (a dropped packet), a
repeated time stamp (a re-published message), two rows swapped (a logger's queue), a gap of seconds.
:func:`repair_imu` takes the raw rows of one stream and ``on_invalid``:

* ``"error"`` — refuse the first defect (``ValueError`` naming the file, the field and the row);
* ``"mask"`` (the default) — runs of non-finite samples spanning up to ``max_mask_s`` (0.25 s:
  50 samples at BROAD's 285 Hz) between the measured neighbours are
  filled (gyro, accelerometer and magnetometer linearly interpolated in time between the
  neighbouring measured samples, held at the ends) and marked in ``ImuData.mask``: the gyro is
  bridged, and estimators make no accelerometer/magnetometer update there (see
  :func:`fgfusion.estimators.run`); a longer run is refused (pass ``drop``);
* ``"drop"`` — non-finite samples are removed (the integrator then steps over the hole).

In every mode but ``error``: a row repeating the previous row's stamp is dropped (the first is kept);
rows out of order are sorted when the disorder is a small local swap (no row more than
``max_swap`` places from its sorted position, at most 1 % of the rows), and the file is refused as
scrambled otherwise; gaps longer than ``gap_factor`` median steps are reported, not filled.

Every repair is counted in the returned report (it goes to ``Sequence.meta["repairs"]``) and
logged with its rows — nothing is dropped or reordered silently.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ON_INVALID", "Repairs", "check_on_invalid", "repair_imu"]

log = logging.getLogger(__name__)

ON_INVALID = ("error", "mask", "drop")
_SHOW = 10  # rows listed per repair in the report and the log


def check_on_invalid(value: str) -> str:
    if value not in ON_INVALID:
        raise ValueError(f"on_invalid={value!r}: expected one of {', '.join(ON_INVALID)}")
    return value


@dataclass
class Repairs:
    """Counts (and the first rows) of each repair of one stream."""

    source: str
    on_invalid: str
    masked: int = 0
    dropped_invalid: int = 0
    dropped_repeated: int = 0
    reordered: int = 0
    bad_stamps: int = 0
    gaps: int = 0
    rows: dict[str, list] = field(default_factory=dict)
    kept: np.ndarray | None = None  # the input rows kept, in output order (to select companion arrays)

    @property
    def total(self) -> int:
        return self.masked + self.dropped_invalid + self.dropped_repeated + self.reordered + self.bad_stamps

    def as_dict(self) -> dict:
        return {"on_invalid": self.on_invalid, "masked": self.masked, "dropped_invalid": self.dropped_invalid,
                "dropped_repeated": self.dropped_repeated, "reordered": self.reordered,
                "bad_stamps": self.bad_stamps, "gaps": self.gaps, "rows": self.rows}

    def note(self, key: str, rows, what: str) -> None:
        rows = [int(r) if isinstance(r, (int, np.integer)) else r for r in rows]
        self.rows[key] = rows[:_SHOW]
        more = f" ... (+{len(rows) - _SHOW})" if len(rows) > _SHOW else ""
        log.warning("%s: %d %s (rows %s%s)", self.source, len(rows), what, rows[:_SHOW], more)


def _runs(bad: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _interp_fill(t: np.ndarray, x: np.ndarray, bad: np.ndarray) -> np.ndarray:
    good = ~bad
    out = x.copy()
    for j in range(x.shape[1]):
        out[bad, j] = np.interp(t[bad], t[good], x[good, j])
    return out


def repair_imu(source: str, t, fields: dict[str, np.ndarray | None], *, on_invalid: str = "mask",
               rows=None, row_word: str = "row", max_mask_s: float = 0.25, max_swap: int = 3,
               gap_factor: float = 20.0):
    """Repair one IMU stream.

    ``source`` names the file (messages start with it); ``t`` (N,) s; ``fields`` name -> (N, 3)
    array or None (e.g. ``{"gyr": ..., "acc": ..., "mag": ...}``); ``rows`` (N,) the file row /
    line / message number of each sample for the messages (default: the sample index).

    Returns ``(t, fields, mask, repairs)``: the repaired arrays, the (N',) bool mask (``True`` =
    measured) and a :class:`Repairs` (``repairs.kept``: the ``rows`` entries kept, in output order).
    """
    check_on_invalid(on_invalid)
    t = np.asarray(t, dtype=np.float64).ravel()
    n = t.shape[0]
    rows = np.arange(n) if rows is None else np.asarray(rows)
    if rows.shape != (n,):
        raise ValueError(f"{source}: rows has shape {rows.shape}, expected ({n},)")
    fields = {k: (None if v is None else np.asarray(v, dtype=np.float64)) for k, v in fields.items()}
    for k, v in fields.items():
        if v is not None and v.shape != (n, 3):
            raise ValueError(f"{source}: {k} has shape {v.shape}, expected ({n}, 3) (one row per time stamp)")
    rep = Repairs(source, on_invalid)
    if n == 0:
        raise ValueError(f"{source}: no samples")

    def take(keep: np.ndarray) -> None:
        nonlocal t, rows, fields
        t, rows = t[keep], rows[keep]
        fields = {k: (None if v is None else v[keep]) for k, v in fields.items()}

    # 1. time stamps that are not numbers: a row without a time cannot be placed
    bad_t = ~np.isfinite(t)
    if bad_t.any():
        i = int(np.flatnonzero(bad_t)[0])
        if on_invalid == "error":
            raise ValueError(f"{source}: {row_word} {rows[i]}: time stamp is not a number ({t[i]!r})")
        rep.bad_stamps = int(bad_t.sum())
        rep.note("bad_stamps", rows[bad_t].tolist(), "row(s) without a finite time stamp dropped")
        take(~bad_t)
        if t.shape[0] == 0:
            raise ValueError(f"{source}: no row has a finite time stamp")

    # 2. order: sort a small local swap, refuse a scrambled file
    d = np.diff(t)
    if (d < 0).any():
        i = int(np.flatnonzero(d < 0)[0]) + 1
        where = f"{source}: {row_word} {rows[i]}: time goes backwards ({t[i - 1]!r} -> {t[i]!r})"
        if on_invalid == "error":
            raise ValueError(where + "; expected strictly increasing time (on_invalid=mask sorts small swaps)")
        order = np.argsort(t, kind="stable")
        moved = order != np.arange(t.shape[0])
        displacement = int(np.abs(order - np.arange(t.shape[0])).max())
        if displacement > max_swap or moved.sum() > max(2, 0.01 * t.shape[0]):
            raise ValueError(f"{where}; {int(moved.sum())} rows out of order, up to {displacement} places: "
                             f"the file looks scrambled (only local swaps of <= {max_swap} rows are sorted)")
        rep.reordered = int(moved.sum())
        rep.note("reordered", rows[moved].tolist(), "row(s) out of time order sorted back (local swaps)")
        take(order)

    # 3. repeated stamps: keep the first row of each
    dup = np.flatnonzero(np.diff(t) == 0) + 1
    if dup.size:
        i = int(dup[0])
        if on_invalid == "error":
            raise ValueError(f"{source}: {row_word} {rows[i]}: time stamp {t[i]!r} repeats the previous "
                             "row's; expected strictly increasing time (on_invalid=mask drops repeats)")
        rep.dropped_repeated = int(dup.size)
        rep.note("dropped_repeated", rows[dup].tolist(), "row(s) repeating the previous time stamp dropped")
        keep = np.ones(t.shape[0], bool)
        keep[dup] = False
        take(keep)

    # 4. non-finite values: mask short runs (filled), drop, or refuse
    n = t.shape[0]
    bad = np.zeros(n, bool)
    first_field = {}
    for k, v in fields.items():
        if v is None:
            continue
        b = ~np.isfinite(v).all(axis=1)
        if b.any():
            first_field[k] = int(np.flatnonzero(b)[0])
        bad |= b
    mask = np.ones(n, bool)
    if bad.any():
        k, i = min(first_field.items(), key=lambda kv: kv[1])
        where = f"{source}: {row_word} {rows[i]}: {k} is not finite ({fields[k][i].tolist()})"
        if on_invalid == "error":
            raise ValueError(where + "; expected finite readings (on_invalid=mask bridges short runs)")
        if bad.all():
            raise ValueError(where + "; no sample of the stream is finite")
        if on_invalid == "drop":
            rep.dropped_invalid = int(bad.sum())
            rep.note("dropped_invalid", rows[bad].tolist(), "sample(s) with non-finite values dropped")
            take(~bad)
            mask = np.ones(t.shape[0], bool)
        else:
            runs = _runs(bad)

            def span(r):  # the time bridged: from the last measured sample before to the first after
                a, b = r
                return float(t[min(b, n - 1)] - t[max(a - 1, 0)])

            longest = max(runs, key=span)
            if span(longest) > max_mask_s:
                a, b = longest
                raise ValueError(f"{source}: {row_word}s {rows[a]}-{rows[b - 1]}: a run of {b - a} non-finite "
                                 f"samples ({span(longest):.3g} s) is longer than max_mask_s={max_mask_s:g}; "
                                 "pass on_invalid=drop to remove them")
            for key, v in fields.items():
                if v is not None:
                    fields[key] = _interp_fill(t, v, ~np.isfinite(v).all(axis=1) | bad)
            mask = ~bad
            rep.masked = int(bad.sum())
            rep.note("masked", rows[bad].tolist(),
                     f"non-finite sample(s) in {len(runs)} run(s) masked (gyro interpolated, no acc/mag update)")

    # 5. gaps: reported (the integrator steps over them), never filled
    if t.shape[0] > 2:
        d = np.diff(t)
        med = float(np.median(d))
        g = np.flatnonzero(d > gap_factor * med)
        if g.size:
            rep.gaps = int(g.size)
            rep.rows["gaps"] = [[int(rows[j + 1]), float(d[j])] for j in g[:_SHOW]]
            log.warning("%s: %d gap(s) longer than %g sample periods (first at %s %s: %.3g s); not filled",
                        source, g.size, gap_factor, row_word, rows[g[0] + 1], d[g[0]])
    rep.kept = rows
    return t, fields, mask, rep


def check_units(source: str, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None = None,
                mag_unit: str = "uT") -> list[str]:
    """Unit sanity from the data (after conversion to SI): a warning per suspicious stream.

    The median |acc| of a hand-held or vehicle IMU is within a few tenths of g; near 1 it was in g
    read as m/s². A gyro above 35 rad/s (2000 °/s, the range of most MEMS gyros; BROAD's fast
    trials reach 20 rad/s) for 1 % of the samples was in deg/s read as rad/s. The earth field is 25-65 µT (with disturbances 10-100 µT); a magnetometer at 0.25-0.65
    was in gauss, near 1e-5 in tesla."""
    out = []
    an = np.linalg.norm(acc[np.isfinite(acc).all(axis=1)], axis=1)
    if an.size:
        med = float(np.median(an))
        if 0.5 < med < 2.0:
            out.append(f"{source}: median |acc| is {med:.3g} m/s^2, about 1 g: the accelerometer looks like it "
                       "is in g read as m/s^2 (acc=g)")
        elif not 4.0 < med < 30.0:
            out.append(f"{source}: median |acc| is {med:.3g} m/s^2, far from 9.81: check the accelerometer unit")
    gn = np.linalg.norm(gyr[np.isfinite(gyr).all(axis=1)], axis=1)
    if gn.size and float(np.percentile(gn, 99)) > 35.0:
        out.append(f"{source}: 1 % of the gyro samples exceed {np.percentile(gn, 99):.3g} rad/s (more than the "
                   "2000 deg/s range of most MEMS gyros): the gyro looks like deg/s read as rad/s (gyr=deg/s)")
    if mag is not None and mag_unit == "uT":
        mn = np.linalg.norm(mag[np.isfinite(mag).all(axis=1)], axis=1)
        if mn.size:
            med = float(np.median(mn))
            if not 10.0 < med < 100.0:
                hint = ("normalised (mag=normalised)" if 0.9 <= med <= 1.1 else "gauss (mag=gauss)"
                        if 0.1 < med < 0.9 else "tesla (mag=T)" if med < 1e-3 else "another unit")
                out.append(f"{source}: median |mag| is {med:.3g} uT, outside the earth's 10-100 uT: "
                           f"the magnetometer looks like {hint}")
    for w in out:
        log.warning("%s", w)
    return out
