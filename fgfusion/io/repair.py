"""Repairs of real IMU logs, counted: the one place every loader sends its raw samples through.

Real logs have defects a strict reader would refuse: a few NaN samples (a dropped packet), a
repeated time stamp (a re-published message), two rows swapped (a logger's queue), a gap of seconds.
:func:`repair_imu` takes the raw rows of one stream and ``on_invalid``. Each field is repaired on
its own: a missing value of one field never touches another's.

* ``"error"`` — refuse the first defect (``ValueError`` naming the file, the field and the row);
* ``"mask"`` (the default) — runs of non-finite gyro or accelerometer samples spanning up to
  ``max_mask_s`` (0.25 s: 50 samples at BROAD's 285 Hz) between the measured neighbours are filled
  (that field alone, linearly interpolated in time between its neighbouring measured samples, held
  at the ends) and marked in ``ImuData.mask``: the gyro is bridged, and estimators make no
  accelerometer/magnetometer update there (see :func:`fgfusion.estimators.run`); a longer run is
  refused (pass ``drop``);
* ``"drop"`` — samples with a non-finite gyro or accelerometer are removed (the integrator then
  steps over the hole).

The magnetometer (an aiding field: a field named ``mag`` or ``*_mag``) is never a reason to fill,
drop or refuse the inertial samples. Where it was not measured — a magnetometer logged slower than
the gyro (empty cells between its samples: a *slower field*, recognised by its regular spacing and
reported with its rate), or a dropout — its values are resampled between its measured samples
(linear in time, held at the ends) and marked not measured (``ImuData.mag_mask``): estimators that
can skip a magnetometer update skip it there. A magnetometer with no finite sample is absent (None).
In ``error`` mode a slower magnetometer is accepted (it is the log's format), a dropout refused.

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

from .. import rotations as rot

__all__ = ["GYRO_SCALES", "ON_INVALID", "Repairs", "check_on_invalid", "check_units", "gyro_scale_from_motion",
           "is_aiding", "repair_imu"]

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
    not_measured: dict[str, int] = field(default_factory=dict)  # field -> samples filled in (kept rows)
    slower: dict[str, dict] = field(default_factory=dict)  # aiding field -> {every_rows, rate_hz}
    rows: dict[str, list] = field(default_factory=dict)
    kept: np.ndarray | None = None  # the input rows kept, in output order (to select companion arrays)
    field_masks: dict[str, np.ndarray] = field(default_factory=dict)  # aiding field -> (N',) True = measured

    @property
    def total(self) -> int:
        return self.masked + self.dropped_invalid + self.dropped_repeated + self.reordered + self.bad_stamps

    def as_dict(self) -> dict:
        return {"on_invalid": self.on_invalid, "masked": self.masked, "dropped_invalid": self.dropped_invalid,
                "dropped_repeated": self.dropped_repeated, "reordered": self.reordered,
                "bad_stamps": self.bad_stamps, "gaps": self.gaps, "not_measured": dict(self.not_measured),
                "slower": {k: dict(v) for k, v in self.slower.items()}, "rows": self.rows}

    def note(self, key: str, rows, what: str) -> None:
        rows = [int(r) if isinstance(r, (int, np.integer)) else r for r in rows]
        self.rows[key] = rows[:_SHOW]
        more = f" ... (+{len(rows) - _SHOW})" if len(rows) > _SHOW else ""
        log.warning("%s: %d %s (rows %s%s)", self.source, len(rows), what, rows[:_SHOW], more)


def _runs(bad: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def is_aiding(name: str) -> bool:
    """The magnetometer aids the attitude; the gyro and accelerometer are the inertial sample."""
    return name == "mag" or name.endswith("_mag")


def _slower_every(bad: np.ndarray) -> int | None:
    """Rows between a field's measured samples when it is logged at a regular lower rate
    (≥ 90 % of its steps within one row of the median step ≥ 2), else None."""
    idx = np.flatnonzero(~bad)
    if idx.size < 3:
        return None
    steps = np.diff(idx)
    k = int(np.median(steps))
    if k >= 2 and np.mean(np.abs(steps - k) <= 1) >= 0.9:
        return k
    return None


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
    the inertial sample measured) and a :class:`Repairs` (``repairs.kept``: the ``rows`` entries
    kept, in output order; ``repairs.field_masks``: per aiding field, ``True`` = measured).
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

    # 4. non-finite values, each field on its own. The inertial fields (gyro, accelerometer):
    # short runs filled and masked, dropped, or refused; the aiding fields (magnetometer) after
    # them: resampled where not measured and marked so, never a reason to touch the others.
    n = t.shape[0]
    bad_of = {k: ~np.isfinite(v).all(axis=1) for k, v in fields.items() if v is not None}
    inertial = [k for k in bad_of if not is_aiding(k)]
    aiding = [k for k in bad_of if is_aiding(k)]
    bad = np.zeros(n, bool)
    for k in inertial:
        bad |= bad_of[k]
    first_field = {k: int(np.flatnonzero(bad_of[k])[0]) for k in inertial if bad_of[k].any()}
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
            rep.note("dropped_invalid", rows[bad].tolist(), "sample(s) with a non-finite gyro or accelerometer dropped")
            take(~bad)
            bad_of = {k: b[~bad] for k, b in bad_of.items()}
            n = t.shape[0]
            mask = np.ones(n, bool)
        else:
            def span(r):  # the time bridged: from the last measured sample before to the first after
                a, b = r
                return float(t[min(b, n - 1)] - t[max(a - 1, 0)])

            for k in inertial:
                runs = _runs(bad_of[k])
                if not runs:
                    continue
                longest = max(runs, key=span)
                if span(longest) > max_mask_s:
                    a, b = longest
                    raise ValueError(f"{source}: {row_word}s {rows[a]}-{rows[b - 1]}: a run of {b - a} non-finite "
                                     f"{k} samples ({span(longest):.3g} s) is longer than max_mask_s={max_mask_s:g}; "
                                     "pass on_invalid=drop to remove them")
            for k in inertial:
                if bad_of[k].any():
                    if bad_of[k].all():
                        raise ValueError(f"{source}: no {k} sample is finite")
                    fields[k] = _interp_fill(t, fields[k], bad_of[k])
                    rep.not_measured[k] = int(bad_of[k].sum())
            mask = ~bad
            rep.masked = int(bad.sum())
            filled = ", ".join(f"{k} {rep.not_measured[k]}" for k in inertial if k in rep.not_measured)
            rep.note("masked", rows[bad].tolist(),
                     f"sample(s) with a non-finite gyro or accelerometer in {len(_runs(bad))} run(s) masked "
                     f"(that field interpolated: {filled}; no acc/mag update there)")
    rate = 1.0 / float(np.median(np.diff(t))) if n > 1 else float("nan")
    for k in aiding:
        b = bad_of[k]
        if not b.any():
            continue
        if b.all():
            log.warning("%s: %s has no finite sample: taken as absent", source, k)
            fields[k] = None
            rep.not_measured[k] = n
            continue
        every = _slower_every(b)
        if every is None and on_invalid == "error":
            i = int(np.flatnonzero(b)[0])
            raise ValueError(f"{source}: {row_word} {rows[i]}: {k} is not finite ({fields[k][i].tolist()}); "
                             "expected finite readings (on_invalid=mask resamples a magnetometer dropout)")
        fields[k] = _interp_fill(t, fields[k], b)
        rep.field_masks[k] = ~b
        rep.not_measured[k] = int(b.sum())
        if every is not None:
            rep.slower[k] = {"every_rows": every, "rate_hz": rate / every}
            log.warning("%s: %s logged at %.3g Hz (every %d %ss of the %.3g Hz stream): resampled between its "
                        "samples (linear in time, held at the ends), %d samples marked not measured",
                        source, k, rate / every, every, row_word, rate, int(b.sum()))
        else:
            rep.note(f"not_measured_{k}", rows[b].tolist(),
                     f"{k} value(s) not finite in {len(_runs(b))} run(s): resampled between its measured "
                     "samples and marked not measured (the gyro and accelerometer kept)")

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


GYRO_SCALES = {"as read": 1.0, "deg/s read as rad/s": np.pi / 180.0, "rad/s read as deg/s": 180.0 / np.pi}


def gyro_scale_from_motion(t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, *, window_s: float = 0.5,
                           smooth_s: float = 0.1, min_tilt_deg: float = 3.0) -> dict | None:
    """Which scale of the gyro agrees with the accelerometer: the decision that a gyro's unit
    cannot be read from its magnitude (a slow deg/s log looks like rad/s, a fast rad/s one like
    deg/s).

    Over windows of ``window_s``, the gravity direction in the body (the accelerometer smoothed
    over ``smooth_s``) at the window's start is carried to its end by the gyro integrated under
    each scale of :data:`GYRO_SCALES` and compared with the measured one. Rotation about gravity
    changes neither, and a still log says nothing, so only windows where the accelerometer's tilt
    changes by ``min_tilt_deg`` count, and of those only the ones whose ends read about gravity
    (``|f|`` within 5 % of its median: no large linear or centripetal acceleration); the right scale leaves the smallest median residual (the gyro's bias and the linear
    acceleration give a few degrees; a wrong one 57× too much or too little rotation). Returns
    ``{"scale": name, "residual_deg": {name: median}, "windows": n}`` or None when fewer than five
    windows tilt or no scale is better than half the others' residual (the data cannot tell)."""
    with np.errstate(over="ignore", invalid="ignore"):  # garbage logs (1e300 values) decide nothing
        return _gyro_scale_from_motion(t, gyr, acc, window_s, smooth_s, min_tilt_deg)


def _gyro_scale_from_motion(t, gyr, acc, window_s, smooth_s, min_tilt_deg):
    t = np.asarray(t, dtype=float)
    ok = np.isfinite(gyr).all(axis=1) & np.isfinite(acc).all(axis=1)
    if ok.sum() < 10:
        return None
    t, gyr, acc = t[ok], np.asarray(gyr, float)[ok], np.asarray(acc, float)[ok]
    dt = np.diff(t)
    med = float(np.median(dt))
    k_s = max(1, int(round(smooth_s / med)))
    kern = np.ones(k_s) / k_s
    u = np.column_stack([np.convolve(acc[:, j], kern, mode="same") for j in range(3)])
    un = np.linalg.norm(u, axis=1)
    # the accelerometer measures the tilt only where it reads about gravity (no large linear or
    # centripetal acceleration): |f| within 5 % of its median
    quiet = np.abs(un - np.median(un)) < 0.05 * np.median(un)
    u /= np.maximum(un, 1e-12)[:, None]
    L = max(2, int(round(window_s / med)))
    starts = np.arange(k_s, len(t) - L - k_s, L)
    if starts.size < 5:
        return None
    # each window's body rotation from start to end, per scale: L steps, vectorised over windows
    res = {}
    for name, scale in GYRO_SCALES.items():
        q = np.tile([1.0, 0.0, 0.0, 0.0], (starts.size, 1))
        for k in range(L):
            i = starts + k
            q = rot.mul(q, rot.exp(scale * gyr[i] * np.minimum(dt[i], 5 * med)[:, None]))
        # a fixed (nav) direction seen in the body: v_end = R_se^T v_start, R_se the start->end rotation
        pred = rot.rotate(rot.conj(q), u[starts])
        res[name] = np.degrees(rot.angle_between_vectors(pred, u[starts + L]))
    measured_tilt = np.degrees(rot.angle_between_vectors(u[starts], u[starts + L]))
    # only where the accelerometer sees the tilt change: a still log says nothing about the unit
    # (a wrong scale's predicted turn alone is no evidence: a bias read 57x too large predicts one)
    moving = (measured_tilt > min_tilt_deg) & quiet[starts] & quiet[starts + L]
    if moving.sum() < 5:
        return None
    meds = {n: float(np.median(r[moving])) for n, r in res.items()}
    best = min(meds, key=meds.get)
    others = [v for n, v in meds.items() if n != best]
    if not meds[best] < 0.5 * min(others):
        return None
    return {"scale": best, "residual_deg": meds, "windows": int(moving.sum())}


def check_units(source: str, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None = None,
                mag_unit: str = "uT", t: np.ndarray | None = None) -> list[str]:
    """Unit sanity from the data (after conversion to SI): a warning per suspicious stream.

    The median |acc| of a hand-held or vehicle IMU is within a few tenths of g; near 1 it was in g
    read as m/s². The gyro: with the time stamps ``t``, its rotation against the accelerometer's
    tilt change (:func:`gyro_scale_from_motion`: a deg/s gyro read as rad/s turns 57× too far, a
    rad/s one read as deg/s 57× too little); without, or when the motion cannot tell, only what is
    impossible: above 35 rad/s (2000 °/s, the range of most MEMS gyros; BROAD's fast trials reach
    20 rad/s) for 1 % of the samples. The earth field is 25-65 µT (with disturbances 10-100 µT); a
    magnetometer at 0.25-0.65 was in gauss, near 1e-5 in tesla."""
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
    motion = None if t is None else gyro_scale_from_motion(t, gyr, acc)
    if motion is not None and motion["scale"] != "as read":
        r = motion["residual_deg"]
        out.append(f"{source}: the gyro looks like {motion['scale']} (gyr="
                   f"{'deg/s' if motion['scale'].startswith('deg') else 'rad/s'}): integrated as read it turns the "
                   f"gravity direction {r['as read']:.3g} deg off the accelerometer's over 0.5 s, as "
                   f"{motion['scale'].split(' read')[0]} {r[motion['scale']]:.3g} deg ({motion['windows']} windows)")
    elif motion is None and gn.size and float(np.percentile(gn, 99)) > 35.0:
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
