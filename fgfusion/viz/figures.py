"""The thesis's figures for any run (matplotlib, headless: the object API on the Agg canvas, so
importing this module never changes the user's pyplot backend).

:func:`plot_run` writes, for one sequence and the methods' tracks:

* ``euler_all``            roll, pitch, yaw (deg) of truth, SLAM, AHRS and every method, one panel
                           per angle (thesis figs 5.2–5.5 put each fusion model next to SLAM and AHRS);
* ``euler_<method>``       the same for one method next to truth, SLAM and AHRS (one figure per
                           method other than the SLAM and AHRS themselves, as in figs 5.2–5.5);
* ``error``                total error against truth (deg) per method;
* ``cov_trace``            trace of the 4×4 quaternion covariance (rad², log scale) per method and
                           of the SLAM stream, the time mean in the legend (the thesis's metric,
                           tables 5.2–5.8);
* ``bias_rest``            gyro bias estimates (deg/s) during the initial rest with the true bias
                           when known (fig. 3.14);
* ``innovations``          innovations per component and their autocorrelation with the ±1.96/√N
                           whiteness band (fig. 3.15, Bar-Shalom's whiteness check).

The SLAM curve is the ``slam`` method's track when present; else, for a simulation, the raw stream
mapped with the simulator's true alignment (labelled so); else there is none. Lines longer than
``MAX_POINTS`` are drawn at a stride (for drawing only; nothing is computed from the drawn points).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .. import metrics
from .. import rotations as rot
from ..types import OrientationTrack, Sequence
from ._common import aligned_slam, cov_trace, true_bias_deg_s, truth_at, valid_only

__all__ = ["plot_run", "make_figures", "plot_group_bars", "group_bar_figure", "MAX_POINTS"]

log = logging.getLogger(__name__)

MAX_POINTS = 20000
_EULER = ("roll", "pitch", "yaw")
_AXES = ("x", "y", "z")
AHRS_NAMES = ("ahrs-ekf",)
SLAM_NAMES = ("slam",)
_STYLE = {"truth": dict(color="k", lw=1.2, ls="-"),
          "slam": dict(color="tab:orange", lw=0.9, ls="-"),
          "ahrs": dict(color="tab:blue", lw=0.9, ls="-")}
_CYCLE = ["tab:red", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan",
          "tab:gray", "navy", "maroon"]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "track"


def _stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_POINTS)))


def _plot(ax, t, y, *, wrap_deg: bool = False, **kw):
    s = _stride(len(t))
    t, y = np.asarray(t, float)[::s], np.asarray(y, float)[::s]
    if wrap_deg and len(y) > 1:
        # an angle crossing ±180°: break the line instead of drawing a vertical stroke
        jumps = np.flatnonzero(np.abs(np.diff(y)) > 180.0) + 1
        t, y = np.insert(t, jumps, np.nan), np.insert(y, jumps, np.nan)
    ax.plot(t, y, **kw)


def _save(fig: Figure, outdir: Path, stem: str, formats: Iterable[str]) -> list[Path]:
    FigureCanvasAgg(fig)
    out = []
    for fmt in formats:
        p = outdir / f"{stem}.{fmt}"
        fig.savefig(p, dpi=120, bbox_inches="tight")
        out.append(p)
    return out


def _slam_curve(sequence: Sequence, tracks: Mapping[str, OrientationTrack]):
    for n in SLAM_NAMES:
        if n in tracks:
            return tracks[n].t, tracks[n].quat_wxyz, "SLAM"
    q = aligned_slam(sequence)
    if q is not None:
        return sequence.slam.t, q, "SLAM (true alignment)"
    return None


def _euler_figure(title, curves) -> Figure:
    fig = Figure(figsize=(9, 7), layout="constrained")
    axs = fig.subplots(3, 1, sharex=True)
    for t, q, label, style in curves:
        e = np.degrees(rot.euler_zyx(q))
        for i in range(3):
            _plot(axs[i], t, e[:, i], label=label, wrap_deg=True, **style)
    for i, ang in enumerate(_EULER):
        axs[i].set_ylabel(f"{ang} (deg)")
        axs[i].grid(alpha=0.3)
    axs[-1].set_xlabel("time (s)")
    _legend(fig, axs[0])
    fig.suptitle(title)
    return fig


def _legend(fig: Figure, ax) -> None:
    """One legend outside the axes, on the right (many methods would hide the data)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, frameon=False)


def _rest_s(sequence: Sequence) -> float | None:
    m = sequence.meta if isinstance(sequence.meta, dict) else {}
    v = m.get("rest_s", (m.get("sim") or {}).get("rest_s") if isinstance(m.get("sim"), Mapping) else None)
    return float(v) if v is not None else None


def plot_run(outdir, sequence: Sequence, tracks: Mapping[str, OrientationTrack], *,
             formats=("png", "pdf")) -> list[Path]:
    """Write the run's figures into ``outdir`` (created); returns the files written."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    for stem, fig in make_figures(sequence, tracks).items():
        files += _save(fig, outdir, stem, tuple(formats))
    log.debug("wrote %d figure files to %s", len(files), outdir)
    return files


def make_figures(sequence: Sequence, tracks: Mapping[str, OrientationTrack]) -> dict[str, Figure]:
    """The run's figures by file stem (see the module docstring), not yet saved. Samples a track
    marks invalid (e.g. the SLAM while tracking is lost) are not drawn."""
    figs: dict[str, Figure] = {}
    tracks = valid_only(tracks)
    colors = {}
    k = 0
    for name in tracks:
        if name in AHRS_NAMES or name in SLAM_NAMES:
            continue
        colors[name] = _CYCLE[k % len(_CYCLE)]
        k += 1

    base = []
    if sequence.truth is not None:
        tv = sequence.truth.valid
        base.append((sequence.truth.t[tv], sequence.truth.quat_wxyz[tv], "truth", _STYLE["truth"]))
    slam = _slam_curve(sequence, tracks)
    if slam is not None:
        base.append((*slam, _STYLE["slam"]))
    ahrs = next((n for n in AHRS_NAMES if n in tracks), None)
    if ahrs is not None:
        base.append((tracks[ahrs].t, tracks[ahrs].quat_wxyz, "AHRS", _STYLE["ahrs"]))
    others = [(tr.t, tr.quat_wxyz, n, dict(color=colors[n], lw=0.9)) for n, tr in tracks.items() if n in colors]
    if base or others:
        fig = _euler_figure(f"{sequence.name}: Euler angles (ZYX)", base + others)
        figs["euler_all"] = fig
        for n, tr in tracks.items():
            if n not in colors:
                continue
            fig = _euler_figure(f"{sequence.name}: {n} with SLAM and AHRS",
                                base + [(tr.t, tr.quat_wxyz, n, dict(color=colors[n], lw=1.0))])
            figs[f"euler_{_safe(n)}"] = fig

    if sequence.truth is not None and tracks:
        fig = Figure(figsize=(9, 4), layout="constrained")
        ax = fig.subplots()
        for n, tr in tracks.items():
            q_ref, use = truth_at(sequence.truth, tr.t)
            if not use.any():
                continue
            e = np.degrees(metrics.total_error(tr.quat_wxyz[use], q_ref[use]))
            rms = np.sqrt(np.mean(e**2))
            style = _STYLE["ahrs"] if n == ahrs else _STYLE["slam"] if n in SLAM_NAMES else dict(color=colors[n])
            _plot(ax, tr.t[use], e, label=f"{n} (RMSE {rms:.2f}°)", lw=0.9,
                  color=style["color"])
        ax.set_xlabel("time (s)")
        ax.set_ylabel("total error (deg)")
        ax.grid(alpha=0.3)
        _legend(fig, ax)
        ax.set_title(f"{sequence.name}: total error against truth")
        figs["error"] = fig

    covs = [(n, tr.t, cov_trace(tr)) for n, tr in tracks.items()]
    covs = [c for c in covs if c[2] is not None]
    if sequence.slam is not None and sequence.slam.cov is not None:
        covs.append(("SLAM stream (reported)", sequence.slam.t, metrics.quat_trace_from_rotcov(sequence.slam.cov)))
    stream_style = dict(color="saddlebrown", ls="--")
    if covs:
        fig = Figure(figsize=(9, 4), layout="constrained")
        ax = fig.subplots()
        for n, t, c in covs:
            style = dict(color=colors.get(n, _STYLE["ahrs"]["color"] if n == ahrs else _STYLE["slam"]["color"]))
            if n.startswith("SLAM stream"):
                style = stream_style
            _plot(ax, t, np.maximum(c, 1e-300), label=f"{n} (mean {np.mean(c):.4g} rad²)", lw=0.9, **style)
        ax.set_yscale("log")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("trace of quaternion covariance (rad²)")
        ax.grid(alpha=0.3, which="both")
        _legend(fig, ax)
        ax.set_title(f"{sequence.name}: covariance trace (thesis metric)")
        figs["cov_trace"] = fig

    biased = [(n, tr) for n, tr in tracks.items() if "gyro_bias" in tr.extras]
    if biased:
        rest = _rest_s(sequence)
        t0 = sequence.imu.t[0]
        t_end = t0 + rest if rest else np.inf
        fig = Figure(figsize=(9, 7), layout="constrained")
        axs = fig.subplots(3, 1, sharex=True)
        truth_b = true_bias_deg_s(sequence)
        for n, tr in biased:
            b = np.degrees(np.asarray(tr.extras["gyro_bias"], float).reshape(len(tr), -1))
            sel = tr.t <= t_end
            for i in range(min(3, b.shape[1])):
                _plot(axs[i], tr.t[sel], b[sel, i], label=n, lw=0.9,
                      color=colors.get(n, _STYLE["ahrs"]["color"]))
        if truth_b is not None:
            tt, bb = truth_b
            sel = tt <= t_end
            if sel.sum() < 2:
                sel = np.ones(len(tt), bool)
            for i in range(3):
                _plot(axs[i], tt[sel], bb[sel, i], label="true bias", color="k", ls="--", lw=1.0)
        for i, ax in enumerate(_AXES):
            axs[i].set_ylabel(f"gyro bias {ax} (deg/s)")
            axs[i].grid(alpha=0.3)
        axs[-1].set_xlabel("time (s)")
        _legend(fig, axs[0])
        fig.suptitle(f"{sequence.name}: gyro bias {'at rest' if rest else 'estimates'}")
        figs["bias_rest"] = fig

    innov = [(n, tr) for n, tr in tracks.items() if "innovation" in tr.extras]
    if innov:
        ncomp = max(np.asarray(tr.extras["innovation"]).reshape(len(tr), -1).shape[1] for _, tr in innov)
        fig = Figure(figsize=(11, 2.4 * ncomp + 1), layout="constrained")
        axs = np.atleast_2d(fig.subplots(ncomp, 2, squeeze=False))
        maxlag = 50
        for n, tr in innov:
            v = np.asarray(tr.extras["innovation"], float).reshape(len(tr), -1)
            for i in range(v.shape[1]):
                ok = np.isfinite(v[:, i])
                if ok.sum() < 3:
                    continue
                color = colors.get(n, _STYLE["ahrs"]["color"])
                _plot(axs[i, 0], tr.t[ok], v[ok, i], lw=0.6, color=color, label=n)
                x = v[ok, i] - v[ok, i].mean()
                lags = np.arange(min(maxlag, len(x) - 1) + 1)
                denom = np.dot(x, x) or 1.0
                ac = np.array([np.dot(x[: len(x) - L], x[L:]) / denom for L in lags])
                axs[i, 1].plot(lags, ac, ".-", ms=3, lw=0.7, color=color, label=n)
                band = 1.96 / np.sqrt(len(x))
                axs[i, 1].axhspan(-band, band, color=color, alpha=0.08)
        for i in range(ncomp):
            axs[i, 0].set_ylabel(f"innovation [{i}]")
            axs[i, 1].set_ylabel("autocorrelation")
            axs[i, 0].grid(alpha=0.3)
            axs[i, 1].grid(alpha=0.3)
        axs[-1, 0].set_xlabel("time (s)")
        axs[-1, 1].set_xlabel("lag (updates)")
        _legend(fig, axs[0, 0])
        fig.suptitle(f"{sequence.name}: innovations and whiteness (±1.96/√N band)")
        figs["innovations"] = fig
    return figs


def _label(row: Mapping) -> str:
    params = row.get("params") or {}
    opts = ",".join(f"{k}={v}" for k, v in params.items() if k != "calibration")
    return f"{row['method']}:{opts}" if opts else str(row["method"])


def plot_group_bars(outdir, rows: list[Mapping], *, metric: str = "total_rmse_deg",
                    formats=("png", "pdf"), title: str | None = None) -> list[Path]:
    """Bar chart of ``metric`` per group and method (BROAD-style results): bar = mean over the
    group's sequences, whisker = min..max over them; the group ``all`` holds every sequence.
    Rows are bench result dicts (``sequence``, ``method``, ``params``, ``groups``, metrics);
    failed rows (``error`` set) and missing values are left out."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    fig = group_bar_figure(rows, metric=metric, title=title)
    return _save(fig, outdir, f"group_bars_{_safe(metric)}", tuple(formats))


def group_bar_figure(rows: list[Mapping], *, metric: str = "total_rmse_deg", title: str | None = None) -> Figure:
    """The figure of :func:`plot_group_bars`, not yet saved."""
    ok = [r for r in rows if not r.get("error") and r.get(metric) is not None
          and np.isfinite(float(r[metric]))]
    if not ok:
        raise ValueError(f"plot_group_bars: no row has a finite {metric!r}")
    methods = list(dict.fromkeys(_label(r) for r in ok))
    groups = ["all"] + list(dict.fromkeys(g for r in ok for g in (r.get("groups") or [])))
    # a group holding every row (BROAD's "all_trials") repeats "all"
    groups = ["all"] + [g for g in groups[1:] if not all(g in (r.get("groups") or []) for r in ok)]
    mean = np.full((len(groups), len(methods)), np.nan)
    lo = np.full_like(mean, np.nan)
    hi = np.full_like(mean, np.nan)
    for gi, g in enumerate(groups):
        for mi, m in enumerate(methods):
            v = [float(r[metric]) for r in ok if _label(r) == m and (g == "all" or g in (r.get("groups") or []))]
            if v:
                mean[gi, mi], lo[gi, mi], hi[gi, mi] = np.mean(v), np.min(v), np.max(v)
    width = 0.8 / len(methods)
    width_in = min(14.0, max(6.0, 0.35 * len(groups) * len(methods) + 3))
    fig = Figure(figsize=(width_in, 4.8), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(groups))
    for mi, m in enumerate(methods):
        pos = x - 0.4 + width * (mi + 0.5)
        has = np.isfinite(mean[:, mi])
        err = np.vstack([mean[has, mi] - lo[has, mi], hi[has, mi] - mean[has, mi]])
        ax.bar(pos[has], mean[has, mi], width, yerr=err, capsize=2, label=m, color=_CYCLE[mi % len(_CYCLE)]
               if mi else "tab:blue", error_kw=dict(lw=0.8))
    ax.set_xticks(x, groups, rotation=30, ha="right")
    ax.set_ylabel(metric.replace("_", " ").replace(" deg", " (deg)"))
    ax.grid(axis="y", alpha=0.3)
    _legend(fig, ax)
    ax.set_title(title or f"{metric} per group (bar: mean, whisker: min–max over sequences)")
    return fig
