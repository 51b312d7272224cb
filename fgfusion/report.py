"""A static, self-contained HTML report of benchmark and tuning results (``fgfusion report``,
``fgfusion bench --report DIR``).

Inputs: bench JSON (``fgfusion bench --json``, or the ``report-data.json`` that ``--report``
writes, which adds the error-over-time series), results stores (``--store``, JSON lines) and tune
JSON (``fgfusion tune --json``). The report is one ``index.html`` that works from ``file://``
without a network: plotly's JavaScript is inlined, every figure's data is embedded.

Sections, per dataset first the figure of the results, as BROAD's paper draws it: one
leaderboard (a row per method with its causal flag, ranked by the mean total RMSE; the mean total,
heading and inclination RMSE; BROAD's groups as columns — undisturbed rotation/translation/
combined, disturbed tapping/vibration/magnets), a bar chart of the mean total RMSE per method and
group, a trial × method heatmap, the filter-vs-smoother pairs; the numbers per trial (folded);
then error over time per trial and method (folded, drawn when opened; the scored phases shaded);
consistency per method (NEES, covariance trace); tune grids with BROAD's TAGP (development and
held-out halves with a split) and TOPT; and the provenance of every input (code, dependencies,
data hashes, each stored row's run identity). One row per (sequence, method, code):
:func:`select_versions`.

Escaping: every string from the inputs reaches the page through Jinja2 with autoescape (HTML) or
as JSON inside ``<script type="application/json">`` with ``<``, ``>``, ``&``, U+2028 and U+2029
written as ``\\uXXXX`` (so no ``</script>`` can end the element); plot labels are HTML-escaped for
plotly, which reads a few tags in labels. The page's own script reads that JSON with
``JSON.parse``; nothing from the data is ever evaluated.

Why Jinja2 and plotly: Jinja2's autoescape makes escaping the default rather than a thing to
remember per field; plotly draws interactive (zoomable) figures from a JSON description and its
one JavaScript file can be inlined, so the report needs no server and no network.
"""

from __future__ import annotations

import html
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import bench
from .commands import add_command
from .fingerprints import jsonable

log = logging.getLogger(__name__)

__all__ = ["Source", "load_source", "error_series", "build_context", "write_report", "json_for_html"]

ANGLES = [("total_rmse_deg", "total"), ("heading_rmse_deg", "heading"), ("inclination_rmse_deg", "inclination")]
MAX_METHODS = 30  # columns of a per-trial table, entries of a leaderboard: a grid store has thousands
MAX_RUNS = 2000  # rows of a store's run-identity table
MAX_POINTS = 1500  # per error-over-time trace: enough to see, small enough to load fast (SVG)


@dataclass
class Source:
    """One input: kind "bench", "store" or "tune"."""
    path: str
    kind: str
    rows: list[dict] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)  # sequence -> error series (error_series)
    tune: dict | None = None
    runs: dict = field(default_factory=dict)  # store: key -> run identity
    codes: dict = field(default_factory=dict)  # store: code digest -> code identity
    keys: list[str] = field(default_factory=list)  # store: the rows' keys, in order


def load_source(path: str | Path) -> Source:
    """Read a bench JSON, a results store (``.jsonl``) or a tune JSON; ValueError naming the file
    when it is none of them."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"report input {p}: no such file")
    text = p.read_text(encoding="utf-8")
    if p.suffix == ".jsonl" or (text.lstrip().startswith("{") and "\n{" in text.strip() and _is_jsonl(text)):
        from .store import ResultStore

        st = ResultStore(p)
        keys = list(st.rows)
        return Source(str(p), "store", rows=[st.rows[k] for k in keys], runs=st.runs, codes=st.codes, keys=keys,
                      meta={"rows": len(keys)})
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"report input {p}: not JSON or JSON lines ({exc})") from None
    if isinstance(data, dict) and "grid" in data and "tagp" in data and "method" in data:
        return Source(str(p), "tune", rows=list(data.get("grid", [])), meta=dict(data.get("meta") or {}), tune=data)
    if isinstance(data, dict) and isinstance(data.get("rows"), list):
        return Source(str(p), "bench", rows=data["rows"], meta=dict(data.get("meta") or {}),
                      series=dict(data.get("series") or {}))
    raise ValueError(f"report input {p}: expected a bench JSON ({{rows, meta}}), a tune JSON "
                     f"({{method, grid, tagp, ...}}) or a results store (.jsonl)")


def _is_jsonl(text: str) -> bool:
    first = text.lstrip().splitlines()[0]
    try:
        rec = json.loads(first)
    except json.JSONDecodeError:
        return False
    return isinstance(rec, dict) and ("key" in rec or "code" in rec)


# ----------------------------------------------------------------------------------------------
# error over time (from tracks: `bench --report`)

def _intervals(t: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    out = []
    m = np.asarray(mask, dtype=bool)
    if m.shape != t.shape or not m.any():
        return out
    edges = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        out.append([float(t[a]), float(t[b - 1])])
    return out


def error_series(sequence, tracks: dict, max_points: int = MAX_POINTS) -> dict | None:
    """Total, heading and inclination error (deg) over the truth's time stamps per method, at most
    ``max_points`` samples (every k-th), and the scored phases (``meta["score_mask"]``) as
    [start, end] intervals; None without truth."""
    from . import metrics

    truth = sequence.truth
    if truth is None or not tracks:
        return None
    t = truth.t
    step = max(1, math.ceil(len(t) / max_points))
    keep = np.arange(0, len(t), step)
    out = {"t": (t[keep] - t[0]).tolist(), "t0": float(t[0]), "methods": {}, "phases": []}
    mask = sequence.meta.get("score_mask")
    if mask is not None:
        out["phases"] = [[a - float(t[0]), b - float(t[0])] for a, b in _intervals(t, np.asarray(mask))]
    for name, track in tracks.items():
        if track.frame != truth.frame:
            continue
        q, _, inside = metrics.resample(track, t)
        ok = inside & truth.valid
        if bool(np.asarray(track.extras.get("heading_free", False)).any()) and ok.any():
            q = metrics.rotate_heading(q, metrics.best_heading_offset(q[ok], truth.quat_wxyz[ok]))
        tot, head, incl = (np.degrees(a) for a in metrics.angle_errors(q, truth.quat_wxyz))
        series = {}
        for label, arr in (("total", tot), ("heading", head), ("inclination", incl)):
            a = np.where(ok, arr, np.nan)[keep]
            series[label] = [None if not np.isfinite(v) else round(float(v), 4) for v in a]
        out["methods"][name] = series
    return out


# ----------------------------------------------------------------------------------------------
# the page's content

def json_for_html(obj) -> str:
    """JSON safe inside a ``<script>`` element and HTML: ``<``, ``>``, ``&``, U+2028/9 escaped."""
    text = obj if isinstance(obj, str) else json.dumps(jsonable(obj), allow_nan=False, default=str)
    return (text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            .replace("\u2028", "\\u2028").replace("\u2029", "\\u2029"))


def _label(row: dict) -> str:
    """The method column: the method with its options and calibration (bench.method_label), and
    with ``--all-versions`` the code version that computed the row."""
    return row.get("_label") or bench.method_label(row)


def _num(v) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _mean(vals) -> float | None:
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def _all_rows(sources: list[Source]) -> list[dict]:
    """Bench and store rows, each with a ``dataset`` (from the row, the store's run identity, or the
    input's single dataset), the code that computed it (``_code``: the store's run identity, a
    bench JSON's provenance) and its age (``_age``: inputs in the order given, a store's code
    versions in the order they were first written: later is newer)."""
    out = []
    n_codes = 0
    for src in sources:
        if src.kind == "tune":
            continue
        single = src.meta.get("datasets") if isinstance(src.meta.get("datasets"), list) else None
        code_order = {c: i for i, c in enumerate(src.codes)}
        bench_code = (src.meta.get("provenance") or {}).get("code_digest")
        for i, r in enumerate(src.rows):
            row = dict(r)
            run = (src.runs.get(src.keys[i]) or {}) if src.kind == "store" else {}
            if not row.get("dataset"):
                row["dataset"] = run.get("dataset") or (single[0] if single and len(single) == 1 else "—")
            row["_code"] = run.get("code") or bench_code
            row["_age"] = (n_codes + code_order.get(row["_code"], len(code_order)), i)
            row["_source"] = src.path
            out.append(row)
        n_codes += len(src.codes) + 1
    return out


def _code_names(sources: list[Source]) -> dict[str, str]:
    """Code digest -> a short name: its git revision when known (``abc1234``, ``+dirty``), else the
    digest's first 8 characters."""
    out = {}
    for src in sources:
        idents = dict(src.codes)
        prov = src.meta.get("provenance") or {}
        if prov.get("code_digest"):
            idents.setdefault(prov["code_digest"], prov.get("code") or {})
        for digest, ident in idents.items():
            git = (ident or {}).get("git")
            out[digest] = (git[:7] + ("+dirty" if git.endswith("+dirty") else "")) if git else digest[:8]
    return out


def select_versions(rows: list[dict], *, all_versions: bool = False, names: dict | None = None) -> tuple[list[dict], dict]:
    """One row per (dataset, sequence, method label, code): a later row of the same run (the store
    keeps every line; data edited in between gives another key) supersedes an earlier one. Across
    code versions: by default each (dataset, method label) shows only its newest code's rows, so a
    method's leaderboard mean and its per-trial cells come from the same code; ``all_versions``
    keeps every version, the method label then naming its code (``mahony @abc1234``).

    Returns the rows and what was done: the code versions seen (``codes``: digest, name, rows,
    shown), and the counts of rows superseded and of rows of older code left out."""
    names = names or {}
    codes: dict = {}
    for r in rows:
        c = codes.setdefault(r.get("_code"), {"digest": r.get("_code"), "name": names.get(r.get("_code"))
                                                or (r.get("_code") or "unknown")[:8], "rows": 0, "age": r["_age"]})
        c["rows"] += 1
        c["age"] = max(c["age"], r["_age"])
    several = len(codes) > 1
    kept = rows
    older = 0
    if several and all_versions:
        kept = [{**r, "_label": f"{bench.method_label(r)} @{codes[r.get('_code')]['name']}"} for r in rows]
    elif several:
        newest: dict = {}
        for r in rows:  # the newest code holding each (dataset, method label)
            k = (r["dataset"], bench.method_label(r))
            if k not in newest or codes[r.get("_code")]["age"] > codes[newest[k]]["age"]:
                newest[k] = r.get("_code")
        kept = [r for r in rows if r.get("_code") == newest[(r["dataset"], bench.method_label(r))]]
        older = len(rows) - len(kept)
    last: dict = {}
    for r in sorted(kept, key=lambda r: r["_age"]):
        last[(r["dataset"], r["sequence"], _label(r), r.get("_code"))] = r
    out = sorted(last.values(), key=lambda r: r["_age"])
    shown = {r.get("_code") for r in out}
    for c in codes.values():
        c["shown"] = c["digest"] in shown
    info = {"codes": sorted(codes.values(), key=lambda c: c["age"]), "several": several,
            "all_versions": all_versions, "older_rows": older, "superseded_rows": len(kept) - len(out)}
    return out, info


# ----------------------------------------------------------------------------------------------
# the leaderboard: methods x groups, as BROAD's paper arranges its figure

# BROAD's groups (trials.json) in the paper's order: (parent, its groups)
BROAD_LAYOUT = (
    ("undisturbed", ("rotation", "translation", "combined")),
    ("disturbed", ("tapping", "vibration", "stationary_magnet", "attached_magnet", "office_environment", "mixed")),
)
# BROAD's categories that cut across those (speed, breaks): not columns (the paper's figure has none)
BROAD_CROSS = ("slow", "fast", "no_breaks", "with_breaks")
ALL_GROUPS = ("all", "all_trials")
SHORT = {"stationary_magnet": "stat. magnet", "attached_magnet": "att. magnet", "office_environment": "office"}
# a causal filter next to the smoother (or offline variant) of the same model
PAIRS = (("vqf", "vqf-offline"), ("fg-isam2", "fg-batch"), ("fg-fixed-lag", "fg-batch"))
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")


def _group_label(g: str) -> str:
    return SHORT.get(g, g.replace("_", " "))


def _columns(rows: list[dict]) -> list[dict]:
    """The leaderboard's group columns for one dataset's rows: BROAD's groups in the paper's order
    (a parent with its groups: ``parent`` names it), then any other group that is neither every
    sequence nor one of BROAD's cross-cutting categories; each with its sequences. (The mean over
    all sequences is the leaderboard's own total column; the bar chart adds it as "all".)"""
    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    members: dict[str, list[str]] = {}
    for r in rows:
        for g in r.get("groups") or []:
            if r["sequence"] not in members.setdefault(g, []):
                members[g].append(r["sequence"])
    cols = []
    used = set(ALL_GROUPS) | set(BROAD_CROSS)
    for parent, children in BROAD_LAYOUT:
        present = [c for c in children if c in members]
        used |= {parent, *children}
        if parent in members:
            cols.append({"key": parent, "label": _group_label(parent), "parent": parent, "sequences": members[parent]})
        cols += [{"key": c, "label": _group_label(c), "parent": parent, "sequences": members[c]} for c in present]
    for g, ss in members.items():
        if g not in used and set(ss) != set(seqs):
            cols.append({"key": g, "label": _group_label(g), "parent": None, "sequences": ss})
    return cols


def _causal(rows: list[dict]) -> dict:
    """Whether a method is causal: the rows' ``causal``/``lookahead_s`` when they carry them (a
    look-ahead shows as "N s ahead"), else the method registry's description ("non-causal",
    "offline", a lag)."""
    from . import estimators

    flags = {r.get("causal") for r in rows if r.get("causal") is not None}
    look = [float(r["lookahead_s"]) for r in rows if _num(r.get("lookahead_s"))]
    if look and max(look) > 0:
        return {"text": f"{max(look):g} s ahead", "causal": flags == {True}, "lookahead_s": max(look), "source": "rows"}
    if flags:
        text = "yes" if flags == {True} else "no" if flags == {False} else "mixed"
        return {"text": text, "causal": flags == {True}, "source": "rows"}
    entry = estimators.METHODS.get(rows[0]["method"])
    summary = (entry.summary if entry is not None else "").lower()
    if not summary:
        return {"text": "?", "causal": None, "source": "unknown"}
    if "non-causal" in summary or "offline" in summary:
        return {"text": "no", "causal": False, "source": "registry"}
    if "lag" in summary:
        return {"text": "lag", "causal": True, "source": "registry"}
    return {"text": "yes", "causal": True, "source": "registry"}


def _board(ds: str, rows: list[dict]) -> dict:
    """One dataset's leaderboard: a row per method (ranked by the mean total RMSE over all its
    sequences), a column per group (mean total RMSE over the group's sequences), the best per column
    marked, the number of sequences where a method misses some of the group's."""
    cols = _columns(rows)
    ok = [r for r in rows if not r.get("error")]
    by: dict[str, list[dict]] = {}
    for r in rows:
        by.setdefault(_label(r), [])
    for r in ok:
        by[_label(r)].append(r)
    entries = []
    for method, rs in by.items():
        e = {"method": method, "n": len({r["sequence"] for r in rs}), "failed": sum(
            1 for r in rows if _label(r) == method and r.get("error")),
             "causal": _causal([r for r in rows if _label(r) == method]), "cells": []}
        for key, short in ANGLES:
            e[short] = _mean(_num(r.get(key)) for r in rs)
        for c in cols:
            sel = [r for r in rs if r["sequence"] in c["sequences"]]
            v = _mean(_num(r.get("total_rmse_deg")) for r in sel)
            e["cells"].append({"value": v, "n": len(sel), "of": len(c["sequences"]), "best": False})
        entries.append(e)
    entries.sort(key=lambda e: (e["total"] is None, e["total"] if e["total"] is not None else 0.0))
    omitted = max(0, len(entries) - MAX_METHODS)
    entries = entries[:MAX_METHODS]
    for i, e in enumerate(entries, 1):
        e["rank"] = i
    for j in range(len(cols)):
        vals = [e["cells"][j]["value"] for e in entries if e["cells"][j]["value"] is not None]
        for e in entries:
            e["cells"][j]["best"] = bool(vals) and e["cells"][j]["value"] == min(vals)
    for short in ("total", "heading", "inclination"):
        vals = [e[short] for e in entries if e[short] is not None]
        for e in entries:
            e[f"best_{short}"] = bool(vals) and e[short] == min(vals)
    parents = []  # the header's first row: (label, span)
    for c in cols:
        name = _group_label(c["parent"]) if c["parent"] else ""
        if parents and parents[-1]["label"] == name and name:
            parents[-1]["span"] += 1
        else:
            parents.append({"label": name, "span": 1})
    return {"dataset": ds, "n": len({r["sequence"] for r in rows}),
            "columns": [{k: v for k, v in c.items() if k != "sequences"} | {"n": len(c["sequences"])} for c in cols],
            "parents": parents, "entries": entries, "omitted": omitted,
            "causal_from_registry": any(e["causal"]["source"] == "registry" for e in entries)}


def _colours(methods: list[str]) -> dict[str, str]:
    return {m: PALETTE[i % len(PALETTE)] for i, m in enumerate(methods)}


def _axis_cap(board: dict) -> float | None:
    """The bar chart's top: a method far worse than the others (overall mean above 3× the median
    method's) would flatten every other bar to the floor; the axis then ends just above the rest,
    and the worse bars are cut there (their values written on them)."""
    totals = [e["total"] for e in board["entries"] if e["total"] is not None]
    if len(totals) < 3:
        return None
    limit = 3 * float(np.median(totals))
    kept = [v for e in board["entries"] if e["total"] is not None and e["total"] <= limit
            for v in [e["total"]] + [c["value"] for c in e["cells"]] if v is not None]
    everything = [v for e in board["entries"] for v in [e["total"]] + [c["value"] for c in e["cells"]] if v is not None]
    if not kept or max(everything) <= 1.15 * max(kept):
        return None
    return 1.15 * max(kept)


def _bar_figure(board: dict) -> dict | None:
    """Mean total RMSE per method and group (BROAD's paper figure): groups on x, a bar per method."""
    import plotly.graph_objects as go

    if not board["entries"]:
        return None
    cols = board["columns"]
    x = [_esc(f"all ({board['n']})")] + [_esc(f"{c['label']} ({c['n']})") for c in cols]
    colours = _colours([e["method"] for e in board["entries"]])
    cap = _axis_cap(board)
    fig = go.Figure()
    for e in board["entries"]:
        y = [e["total"]] + [c["value"] for c in e["cells"]]
        cut = [f"{v:.0f}" if cap is not None and v is not None and v > cap else "" for v in y]
        fig.add_trace(go.Bar(x=x, y=y, name=_esc(e["method"]), marker_color=colours[e["method"]],
                             text=cut, textposition="inside", insidetextanchor="end", textangle=-90,
                             textfont={"size": 10},
                             hovertemplate="%{x}: %{y:.3f} deg<extra>" + _esc(e["method"]) + "</extra>"))
    title = f"mean total RMSE per group · {board['dataset']}"
    if cap is not None:
        title += f" (axis cut at {cap:.1f}°: the bars above are cut, their values on them)"
    fig.update_layout(barmode="group", title=_esc(title), title_font_size=14,
                      yaxis_title="mean total RMSE (deg)", height=460,
                      yaxis_range=[0, cap] if cap is not None else None,
                      legend={"orientation": "h", "x": 0, "y": 1.0, "yanchor": "bottom"},
                      margin={"l": 60, "r": 20, "t": 90, "b": 40})
    return json.loads(fig.to_json())


def _heatmap_figure(ds: str, rows: list[dict], methods: list[str]) -> dict | None:
    """Total RMSE per trial (rows) and method (columns), the value written in each cell; coloured on
    a log scale (0.5° against 1° matters as much as 5° against 10°, and one failing method does not
    wash out the others)."""
    import plotly.graph_objects as go

    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    if not seqs or not methods:
        return None
    cell = {(r["sequence"], _label(r)): r for r in rows}
    vals = [[None if (r := cell.get((s, m))) is None or r.get("error") else _num(r.get("total_rmse_deg"))
             for m in methods] for s in seqs]
    finite = [v for line in vals for v in line if v is not None and v > 0]
    if not finite:
        return None
    lo, hi = min(finite), max(finite)
    ticks = [t for t in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200) if lo / 2 <= t <= hi * 2]
    z = [[None if v is None else float(np.log10(max(v, lo))) for v in line] for line in vals]
    fig = go.Figure(go.Heatmap(
        x=[_esc(m) for m in methods], y=[_esc(s) for s in seqs], z=z, customdata=vals, colorscale="YlOrRd",
        zmin=float(np.log10(lo)), zmax=float(np.log10(hi)),
        text=[[None if v is None else f"{v:.2f}" for v in line] for line in vals], texttemplate="%{text}",
        textfont={"size": 11}, xgap=1, ygap=1,
        colorbar={"title": "deg", "tickvals": [float(np.log10(t)) for t in ticks], "ticktext": [f"{t:g}" for t in ticks]},
        hovertemplate="%{y}<br>%{x}: %{customdata:.3f} deg<extra></extra>"))
    fig.update_layout(title=_esc(f"total RMSE per trial · {ds}"), height=max(320, 24 * len(seqs) + 150),
                      yaxis={"autorange": "reversed", "type": "category"}, xaxis={"type": "category", "side": "top"},
                      margin={"l": 260, "r": 20, "t": 90, "b": 20})
    return json.loads(fig.to_json())


def _pairs(ds: str, rows: list[dict], ranked: list[str]) -> tuple[list[dict], dict | None]:
    """Each causal filter next to its smoother / offline variant (PAIRS) where both ran: the means,
    the ratio, on how many trials the smoother is better; a scatter of the trials (filter on x,
    smoother on y: below the diagonal the smoother is better). A method run with several settings
    (a grid) is represented by its best-ranked one (``ranked``: the leaderboard's order)."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    ok = [r for r in rows if not r.get("error") and _num(r.get("total_rmse_deg")) is not None]
    by_label: dict[str, dict[str, float]] = {}
    method_of: dict[str, str] = {}
    for r in ok:
        by_label.setdefault(_label(r), {})[r["sequence"]] = _num(r["total_rmse_deg"])
        method_of[_label(r)] = r["method"]
    best: dict[str, str] = {}
    for label in ranked:
        if label in method_of:
            best.setdefault(method_of[label], label)
    out = []
    for f, sm in PAIRS:
        if f not in best or sm not in best:
            continue
        fl, sl = best[f], best[sm]
        fv, sv = by_label[fl], by_label[sl]
        shared = [s for s in fv if s in sv]
        if not shared:
            continue
        a, b = [fv[s] for s in shared], [sv[s] for s in shared]
        out.append({"filter": fl, "smoother": sl, "n": len(shared), "filter_mean": float(np.mean(a)),
                    "smoother_mean": float(np.mean(b)), "ratio": float(np.mean(b) / np.mean(a)) if np.mean(a) else None,
                    "smoother_better": sum(y < x for x, y in zip(a, b)), "sequences": shared, "a": a, "b": b})
    if not out:
        return [], None
    fig = make_subplots(rows=1, cols=len(out), subplot_titles=[_esc(f"{p['filter']} vs {p['smoother']}") for p in out])
    for c, p in enumerate(out, 1):
        hi = max(p["a"] + p["b"]) * 1.05
        fig.add_trace(go.Scatter(x=[0, hi], y=[0, hi], mode="lines", line={"dash": "dot", "color": "#999"},
                                 showlegend=False, hoverinfo="skip"), row=1, col=c)
        fig.add_trace(go.Scatter(x=p["a"], y=p["b"], mode="markers", text=[_esc(s) for s in p["sequences"]],
                                 marker={"size": 8, "color": PALETTE[(c - 1) % len(PALETTE)]}, showlegend=False,
                                 hovertemplate="%{text}<br>filter %{x:.3f}°, smoother %{y:.3f}°<extra></extra>"),
                      row=1, col=c)
        fig.update_xaxes(title_text=_esc(f"{p['filter']} (deg)"), range=[0, hi], row=1, col=c)
        fig.update_yaxes(title_text=_esc(f"{p['smoother']} (deg)"), range=[0, hi], row=1, col=c)
    fig.update_layout(title=_esc(f"filter vs smoother per trial (total RMSE; below the diagonal the smoother is better) · {ds}"),
                      height=380, margin={"l": 60, "r": 20, "t": 80, "b": 50})
    for p in out:
        del p["a"], p["b"]
    return out, json.loads(fig.to_json())


def _trial_tables(ds: str, rows: list[dict], methods: list[str], omitted: int) -> list[dict]:
    """One dataset's numbers per trial, per metric: sequences × methods (the leaderboard's order and
    selection), the best (lowest) per row marked."""
    tables = []
    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    cell = {(r["sequence"], _label(r)): r for r in rows}
    for key, short in ANGLES:
        body = []
        for s in seqs:
            vals = []
            for m in methods:
                r = cell.get((s, m))
                v = None if r is None or r.get("error") else _num(r.get(key))
                vals.append({"value": v, "failed": bool(r is not None and r.get("error")),
                             "error": (r or {}).get("error")})
            finite = [c["value"] for c in vals if c["value"] is not None]
            best = min(finite) if finite else None
            for c in vals:
                c["best"] = best is not None and c["value"] == best
            body.append({"sequence": s, "cells": vals})
        tables.append({"dataset": ds, "metric": short, "key": key, "methods": methods, "rows": body,
                       "omitted": omitted})
    return tables


def _esc(text: str) -> str:
    """A label for plotly, which reads some HTML tags in text: entities show the characters."""
    return html.escape(str(text), quote=False)


def _error_figure(name: str, series: dict) -> dict:
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.06,
                        subplot_titles=["total error (deg)", "heading error (deg)", "inclination error (deg)"])
    for i, (method, s) in enumerate(series["methods"].items()):
        for j, part in enumerate(("total", "heading", "inclination"), 1):
            fig.add_trace(go.Scatter(x=series["t"], y=s[part], mode="lines", name=_esc(method),
                                       legendgroup=_esc(method), showlegend=j == 1,
                                       line={"width": 1, "color": PALETTE[i % len(PALETTE)]}), row=j, col=1)
    for a, b in series.get("phases", []):
        for j in (1, 2, 3):
            fig.add_vrect(x0=a, x1=b, fillcolor="#888", opacity=0.12, line_width=0, row=j, col=1)
    fig.update_layout(title=_esc(f"{name}: error over time" + (" (shaded: scored movement phases)"
                                                                if series.get("phases") else "")),
                      height=620, margin={"l": 50, "r": 20, "t": 60, "b": 40}, hovermode="x unified")
    fig.update_xaxes(title_text="time since start (s)", row=3, col=1)
    return json.loads(fig.to_json())


def _consistency_figure(entries: list[dict]) -> dict:
    import plotly.graph_objects as go

    entries = [e for e in entries if e.get("nees") is not None]
    fig = go.Figure(go.Bar(x=[_esc(e["method"]) for e in entries], y=[e["nees"] for e in entries],
                           marker_color="#1f77b4"))
    fig.add_hline(y=3.0, line_dash="dash", annotation_text="3 (a consistent 3-DoF estimate)")
    fig.update_layout(title="mean NEES per method (over all scored samples and sequences)", yaxis_type="log",
                      height=380, margin={"l": 50, "r": 20, "t": 60, "b": 80})
    return json.loads(fig.to_json())


def _tune_section(src: Source, index: int) -> dict:
    """A tune JSON's figures: the mean total RMSE per grid point (the TAGP criterion) over the
    sequences, and with a split over the development half (where TAGP was chosen) and, next to
    it, the held-out half; a heatmap for two parameters (cells labelled), a curve for one, and for
    three or more a slice through the TAGP along each parameter."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    tune = src.tune
    grid = tune.get("grid_values") or {}
    names = list(grid)
    seqs = list(dict.fromkeys(r["sequence"] for r in tune["grid"]))
    split = tune.get("split") or {}
    parts = [("development", split.get("development") or []), ("held out", split.get("held_out") or [])] \
        if split.get("development") else [("all", seqs)]
    means = []
    for _, part in parts:
        acc: dict[tuple, list] = {}
        for r in tune["grid"]:
            if r["sequence"] in part:
                acc.setdefault(tuple(r["params"].get(n) for n in names), []).append(_num(r.get("total_rmse_deg")))
        means.append({p: (None if any(v is None for v in vs) or len(vs) < len(part) else float(np.mean(vs)))
                      for p, vs in acc.items()})
    titles = [f"{label} ({len(part)} sequences)" for label, part in parts]
    tagp = tune.get("tagp") or {}
    tp = tagp.get("params") or {}
    at = tuple(tp.get(n) for n in names)
    figs = []
    axes = [_axis(grid[n]) for n in names]
    marker = {"symbol": "x", "size": 14, "color": "red"}
    title = _esc(f"{tune['method']}: mean total RMSE per grid point" + (" (TAGP chosen on the development half)"
                                                                      if split else ""))
    if len(names) == 2:
        # grid points are discrete: categories, each cell labelled with its value
        xs, ys = ([_axis_label(v) for v in grid[n]] for n in names)
        fig = make_subplots(rows=1, cols=len(parts), subplot_titles=titles, horizontal_spacing=0.12)
        for c, mean in enumerate(means, 1):
            z = [[mean.get((x, y)) for x in grid[names[0]]] for y in grid[names[1]]]
            right = (c / len(parts)) - (0.06 if c < len(parts) else 0.0)  # the subplot's right edge
            fig.add_trace(go.Heatmap(x=xs, y=ys, z=z, colorscale="Viridis_r", texttemplate="%{z:.3f}",
                                     colorbar={"title": "deg", "x": right + 0.005, "len": 0.9, "thickness": 12},
                                     hovertemplate=f"{_esc(names[0])}=%{{x}}<br>{_esc(names[1])}=%{{y}}"
                                                   "<br>%{z:.3f} deg<extra></extra>"), row=1, col=c)
            if tp:
                fig.add_trace(go.Scatter(x=[_axis_label(at[0])], y=[_axis_label(at[1])], mode="markers", name="TAGP",
                                         marker={"symbol": "square-open", "size": 34, "color": "red",
                                                 "line": {"width": 3}}, showlegend=c == 1), row=1, col=c)
            fig.update_xaxes(title_text=_esc(names[0]), type="category", row=1, col=c)
            fig.update_yaxes(title_text=_esc(names[1]), type="category", row=1, col=c)
        fig.update_layout(title=title, height=480)
        figs.append(json.loads(fig.to_json()))
    elif len(names) == 1:
        (xs, xtype), = axes
        fig = go.Figure()
        for (label, _), mean in zip(parts, means):
            fig.add_trace(go.Scatter(x=xs, y=[mean.get((x,)) for x in grid[names[0]]], mode="lines+markers",
                                     name=_esc(label)))
        if tp:
            fig.add_trace(go.Scatter(x=[_axis_value(at[0], xtype)], y=[means[0].get(at)], mode="markers+text",
                                     text=["TAGP"], textposition="top center", name="TAGP", marker=marker))
        fig.update_layout(title=title, xaxis_title=_esc(names[0]), yaxis_title="mean total RMSE (deg)", height=420,
                          xaxis_type=xtype)
        figs.append(json.loads(fig.to_json()))
    elif len(names) > 2 and tp:
        # three or more parameters: a slice through the TAGP along each one (the others at TAGP's values)
        fig = make_subplots(rows=1, cols=len(names), shared_yaxes=True, subplot_titles=[_esc(n) for n in names])
        for c, (n, (xs, xtype)) in enumerate(zip(names, axes), 1):
            for k, ((label, _), mean) in enumerate(zip(parts, means)):
                ys = [mean.get(at[:c - 1] + (v,) + at[c:]) for v in grid[n]]
                fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines+markers", name=_esc(label), legendgroup=label,
                                         line={"color": PALETTE[k]}, showlegend=c == 1), row=1, col=c)
            fig.add_trace(go.Scatter(x=[_axis_value(at[c - 1], xtype)], y=[means[0].get(at)], mode="markers",
                                     marker=marker, name="TAGP", showlegend=c == 1), row=1, col=c)
            fig.update_xaxes(type=xtype, row=1, col=c)
        fig.update_layout(title=_esc(f"{tune['method']}: mean total RMSE, each parameter varied with the others "
                                     "at the TAGP"), yaxis_title="deg", height=420)
        figs.append(json.loads(fig.to_json()))
    topt = [{"sequence": s, **(v or {})} for s, v in (tune.get("topt") or {}).items()]
    return {"index": index, "path": src.path, "method": tune["method"], "fixed": tune.get("fixed_params") or {},
            "grid_names": names, "grid_sizes": [len(grid[n]) for n in names], "tagp": tagp, "topt": topt,
            "split": tune.get("split"), "figures": figs, "sequences": len(seqs)}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _axis_label(v) -> str:
    """A grid value as a category label: words as written, None as "none", booleans as on the
    command line ("true"/"false")."""
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    return _esc(f"{v:g}" if isinstance(v, float) else str(v))


def _axis(values: list) -> tuple[list, str]:
    """A grid parameter's axis: numbers on a linear axis, anything else (words such as
    ``init=auto/broad``, ``none``, booleans) as categories in the grid's order."""
    if all(_is_number(v) for v in values):
        return [float(v) for v in values], "linear"
    return [_axis_label(v) for v in values], "category"


def _axis_value(v, axis_type: str):
    return float(v) if axis_type == "linear" and _is_number(v) else _axis_label(v)


def _provenance(src: Source) -> dict:
    meta = src.meta
    prov = meta.get("provenance") or {}
    out = {"path": src.path, "kind": src.kind, "rows": len(src.rows),
           "facts": [(k, meta.get(k)) for k in ("date_utc", "fgfusion_version", "python", "machine", "engine",
                                                "workers", "scheduler", "calibration", "euler", "store")
                     if meta.get(k) is not None],
           "datasets": meta.get("datasets") or [], "code": prov.get("code"), "code_digest": prov.get("code_digest"),
           "data": sorted((prov.get("data_sha256") or {}).items()), "codes": [], "runs": [], "runs_omitted": 0}
    if src.kind == "store":
        out["codes"] = sorted(src.codes.items())
        out["runs_omitted"] = max(0, len(src.keys) - MAX_RUNS)
        for key, row in list(zip(src.keys, src.rows))[:MAX_RUNS]:
            run = src.runs.get(key) or {}
            out["runs"].append({"key": key, "sequence": row.get("sequence"), "method": row.get("method"),
                                "dataset": run.get("dataset"), "data": (run.get("data_sha256") or "")[:16],
                                "params": json.dumps(run.get("params", row.get("params")), sort_keys=True, default=str),
                                "scoring": json.dumps(run.get("scoring"), sort_keys=True),
                                "code": run.get("code"), "files": json.dumps(
                                    {k: run.get(k) for k in ("calibration", "slam") if run.get(k)}, default=str)})
    return out


def build_context(sources: list[Source], *, all_versions: bool = False) -> dict:
    """Everything the template shows (plain data: strings are escaped by the template). Per dataset:
    one leaderboard (methods × groups), its bar chart, the trial × method heatmap, the filter vs
    smoother pairs and the numbers per trial; then error over time, consistency, tune grids and
    provenance. One row per (sequence, method, code): :func:`select_versions`."""
    rows, versions = select_versions(_all_rows(sources), all_versions=all_versions, names=_code_names(sources))
    datasets, figures = [], {}
    for d, ds in enumerate(dict.fromkeys(r["dataset"] for r in rows)):
        rs = [r for r in rows if r["dataset"] == ds]
        board = _board(ds, rs)
        methods = [e["method"] for e in board["entries"]]
        section = {"id": d, "dataset": ds, "board": board, "n_sequences": len({r["sequence"] for r in rs}),
                   "tables": _trial_tables(ds, rs, methods, board["omitted"]), "figures": []}
        for kind, fig in (("bars", _bar_figure(board)), ("heatmap", _heatmap_figure(ds, rs, methods))):
            if fig is not None:
                figures[f"{kind}-{d}"] = fig
                section["figures"].append({"id": f"{kind}-{d}", "kind": kind})
        pairs, pair_fig = _pairs(ds, rs, methods)
        section["pairs"] = pairs
        if pair_fig is not None:
            figures[f"pairs-{d}"] = pair_fig
            section["pairs_figure"] = f"pairs-{d}"
        datasets.append(section)
    error_figures = []
    series = [(name, s) for src in sources for name, s in src.series.items() if s]
    for i, (name, s) in enumerate(series):
        error_figures.append({"id": f"err-{i}", "title": name})
        figures[f"err-{i}"] = _error_figure(name, s)
    # consistency: per method over every dataset
    consistency = []
    for m in dict.fromkeys(_label(r) for r in rows):
        rs = [r for r in rows if _label(r) == m and not r.get("error")]
        if not rs:
            continue
        consistency.append({"method": m, "n": len({(r["dataset"], r["sequence"]) for r in rs}),
                            "nees": _mean(_num(r.get("nees_mean")) for r in rs),
                            "cov": _mean(_num(r.get("mean_cov_trace_rad2")) for r in rs)})
    consistency = [e for e in consistency if e["nees"] is not None or e["cov"] is not None]
    cons_fig = None
    if any(e["nees"] is not None for e in consistency):
        cons_fig = "consistency"
        figures[cons_fig] = _consistency_figure(consistency)
    tunes = [_tune_section(src, i) for i, src in enumerate(s for s in sources if s.kind == "tune")]
    for t in tunes:
        for j, fig in enumerate(t["figures"]):
            figures[f"tune-{t['index']}-{j}"] = fig
    failed = [r for r in rows if r.get("error")]
    return {"datasets": datasets, "error_figures": error_figures, "consistency": consistency,
            "consistency_figure": cons_fig, "tunes": tunes, "provenance": [_provenance(s) for s in sources],
            "failed": failed, "inputs": [s.path for s in sources], "versions": versions, "figures": figures,
            "n_rows": len(rows), "n_sequences": len({(r["dataset"], r["sequence"]) for r in rows})}


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.4g}"
        return f"{v:.{digits}f}"
    return str(v)


def render(context: dict) -> str:
    import jinja2
    import plotly.offline

    env = jinja2.Environment(loader=jinja2.PackageLoader("fgfusion", "templates"),
                             autoescape=jinja2.select_autoescape(default=True, default_for_string=True),
                             undefined=jinja2.StrictUndefined)
    env.filters["fmt"] = _fmt
    env.filters["json_script"] = lambda obj: jinja2.utils.markupsafe.Markup(json_for_html(obj))
    plotly_js = plotly.offline.get_plotlyjs()
    if "</script" in plotly_js.lower():  # would end the inline element early
        raise RuntimeError("plotly's JavaScript contains '</script': cannot inline it")
    ctx = {k: v for k, v in context.items() if k != "figures"}
    return env.get_template("report.html.j2").render(
        **ctx, plotly_js=jinja2.utils.markupsafe.Markup(plotly_js),
        figures_json=jinja2.utils.markupsafe.Markup(json_for_html(context["figures"])))


def write_report(inputs: list, out_dir: str | Path, *, all_versions: bool = False) -> Path:
    """Write ``out_dir/index.html`` from ``inputs`` (paths or :class:`Source` objects); returns its
    path. ``all_versions``: every code version's rows side by side (default: each method's newest)."""
    sources = [s if isinstance(s, Source) else load_source(s) for s in inputs]
    if not sources:
        raise ValueError("report: no inputs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = out / "index.html"
    page.write_text(render(build_context(sources, all_versions=all_versions)), encoding="utf-8")
    return page


def register(subparsers) -> None:
    p = add_command(subparsers, "report", cmd_report,
                    "an HTML report (leaderboards, per-trial tables, plots, provenance) from results")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="bench JSON, results store (.jsonl) or tune JSON")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="directory for index.html")
    p.add_argument("--all-versions", action="store_true",
                   help="a store holding rows of several code versions: show every version side by side "
                        "(default: each method's newest)")


def cmd_report(args) -> int:
    """Write a static, self-contained HTML report (works from file:// offline) of bench JSON files,
    results stores (.jsonl) and tune JSON files. pip install 'fgfusion[report]'."""
    try:
        import jinja2  # noqa: F401
        import plotly  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(f"fgfusion report needs {exc.name}: pip install 'fgfusion[report]'") from None
    page = write_report(args.inputs, args.out, all_versions=args.all_versions)
    print(f"wrote {page}")
    return 0
