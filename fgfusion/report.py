"""A static, self-contained HTML report of benchmark and tuning results (``fgfusion report``,
``fgfusion bench --report DIR``).

Inputs: bench JSON (``fgfusion bench --json``, or the ``report-data.json`` that ``--report``
writes, which adds the error-over-time series), results stores (``--store``, JSON lines) and tune
JSON (``fgfusion tune --json``). The report is one ``index.html`` that works from ``file://``
without a network: plotly's JavaScript is inlined, every figure's data is embedded.

Sections: a leaderboard per dataset and per BROAD group (mean RMSE over the sequences, ranked);
per-trial tables (total, heading and inclination RMSE; the best per row marked; columns sortable);
error over time per trial and method (total, heading, inclination; the scored phases — BROAD's
movement phases — shaded; zoomable); consistency per method (NEES, covariance trace); tune
heatmaps with BROAD's TAGP and TOPT; and the provenance of every input (code, dependencies,
data hashes, each stored row's run identity).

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
    text = obj if isinstance(obj, str) else json.dumps(bench._jsonable(obj), allow_nan=False, default=str)
    return (text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
            .replace("\u2028", "\\u2028").replace("\u2029", "\\u2029"))


def _label(row: dict) -> str:
    return bench.method_label(row)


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
    """Bench and store rows (without error), each with a ``dataset`` (from the row, the store's run
    identity, or the input's single dataset)."""
    out = []
    for src in sources:
        if src.kind == "tune":
            continue
        single = src.meta.get("datasets") if isinstance(src.meta.get("datasets"), list) else None
        for i, r in enumerate(src.rows):
            row = dict(r)
            if not row.get("dataset"):
                run = src.runs.get(src.keys[i]) if src.kind == "store" else None
                row["dataset"] = (run or {}).get("dataset") or (single[0] if single and len(single) == 1 else "—")
            row["_source"] = src.path
            out.append(row)
    return out


def _leaderboard(rows: list[dict], title: str) -> dict:
    by: dict[str, list[dict]] = {}
    for r in rows:
        if not r.get("error"):
            by.setdefault(_label(r), []).append(r)
    entries = []
    for method, rs in by.items():
        e = {"method": method, "n": len({r["sequence"] for r in rs})}
        for key, short in ANGLES:
            e[short] = _mean(_num(r.get(key)) for r in rs)
        e["nees"] = _mean(_num(r.get("nees_mean")) for r in rs)
        entries.append(e)
    entries.sort(key=lambda e: (e["total"] is None, e["total"] if e["total"] is not None else 0.0))
    for i, e in enumerate(entries, 1):
        e["rank"] = i
    return {"title": title, "entries": entries[:MAX_METHODS], "omitted": max(0, len(entries) - MAX_METHODS)}


def _trial_tables(rows: list[dict]) -> list[dict]:
    """Per dataset and metric: sequences × methods, the best (lowest) per row marked."""
    tables = []
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    for ds in datasets:
        rs = [r for r in rows if r["dataset"] == ds]
        methods = list(dict.fromkeys(_label(r) for r in rs))
        omitted = 0
        if len(methods) > MAX_METHODS:  # a grid: the best MAX_METHODS by mean total RMSE
            best = [e["method"] for e in _leaderboard(rs, "")["entries"]]
            omitted = len(methods) - len(best)
            methods = [m for m in methods if m in best]
        seqs = list(dict.fromkeys(r["sequence"] for r in rs))
        cell = {(r["sequence"], _label(r)): r for r in rs}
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
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
               "#bcbd22", "#17becf"]
    for i, (method, s) in enumerate(series["methods"].items()):
        for j, part in enumerate(("total", "heading", "inclination"), 1):
            fig.add_trace(go.Scatter(x=series["t"], y=s[part], mode="lines", name=_esc(method),
                                       legendgroup=_esc(method), showlegend=j == 1,
                                       line={"width": 1, "color": palette[i % len(palette)]}), row=j, col=1)
    for a, b in series.get("phases", []):
        for j in (1, 2, 3):
            fig.add_vrect(x0=a, x1=b, fillcolor="#888", opacity=0.12, line_width=0, row=j, col=1)
    fig.update_layout(title=_esc(f"{name}: error over time" + (" (shaded: scored movement phases)"
                                                                if series.get("phases") else "")),
                      height=620, margin={"l": 50, "r": 20, "t": 60, "b": 40}, hovermode="x unified")
    fig.update_xaxes(title_text="time since start (s)", row=3, col=1)
    return json.loads(fig.to_json())


def _consistency_figure(board: dict) -> dict:
    import plotly.graph_objects as go

    entries = [e for e in board["entries"] if e.get("nees") is not None]
    fig = go.Figure(go.Bar(x=[_esc(e["method"]) for e in entries], y=[e["nees"] for e in entries],
                           marker_color="#1f77b4"))
    fig.add_hline(y=3.0, line_dash="dash", annotation_text="3 (a consistent 3-DoF estimate)")
    fig.update_layout(title="mean NEES per method (over all scored samples and sequences)", yaxis_type="log",
                      height=380, margin={"l": 50, "r": 20, "t": 60, "b": 80})
    return json.loads(fig.to_json())


def _tune_section(src: Source, index: int) -> dict:
    import plotly.graph_objects as go

    tune = src.tune
    grid = tune.get("grid_values") or {}
    names = list(grid)
    seqs = list(dict.fromkeys(r["sequence"] for r in tune["grid"]))
    # mean total RMSE over the sequences per grid point (the TAGP criterion)
    acc: dict[tuple, list] = {}
    for r in tune["grid"]:
        point = tuple(r["params"].get(n) for n in names)
        acc.setdefault(point, []).append(_num(r.get("total_rmse_deg")))
    mean = {p: (None if any(v is None for v in vs) or len(vs) < len(seqs) else float(np.mean(vs)))
            for p, vs in acc.items()}
    tagp = tune.get("tagp") or {}
    tp = tagp.get("params") or {}
    figs = []
    axes = [_axis(grid[n]) for n in names]
    if len(names) == 2:
        (xs, xtype), (ys, ytype) = axes
        z = [[mean.get((x, y)) for x in grid[names[0]]] for y in grid[names[1]]]
        fig = go.Figure(go.Heatmap(x=xs, y=ys, z=z, colorscale="Viridis_r",
                                   colorbar={"title": "mean total RMSE (deg)"},
                                   hovertemplate=f"{_esc(names[0])}=%{{x}}<br>{_esc(names[1])}=%{{y}}"
                                                 "<br>%{z:.3f} deg<extra></extra>"))
        if tp:
            fig.add_trace(go.Scatter(x=[_axis_value(tp.get(names[0]), xtype)], y=[_axis_value(tp.get(names[1]), ytype)],
                                     mode="markers+text", text=["TAGP"], textposition="top center", name="TAGP",
                                     marker={"symbol": "x", "size": 14, "color": "red"}))
        fig.update_layout(title=_esc(f"{tune['method']}: mean total RMSE over {len(seqs)} sequences"),
                          xaxis_title=_esc(names[0]), yaxis_title=_esc(names[1]), height=520,
                          xaxis_type=xtype, yaxis_type=ytype)
        figs.append(json.loads(fig.to_json()))
    elif len(names) == 1:
        (xs, xtype), = axes
        fig = go.Figure(go.Scatter(x=xs, y=[mean.get((x,)) for x in grid[names[0]]], mode="lines+markers",
                                   name="mean total RMSE"))
        if tp:
            x = _axis_value(tp.get(names[0]), xtype)
            fig.add_trace(go.Scatter(x=[x], y=[mean.get((tp.get(names[0]),))], mode="markers+text", text=["TAGP"],
                                     textposition="top center", name="TAGP",
                                     marker={"symbol": "x", "size": 14, "color": "red"}))
        fig.update_layout(title=_esc(f"{tune['method']}: mean total RMSE over {len(seqs)} sequences"),
                          xaxis_title=_esc(names[0]), yaxis_title="deg", height=420, xaxis_type=xtype)
        figs.append(json.loads(fig.to_json()))
    elif len(names) > 2 and tp:
        # three or more parameters: a slice through the TAGP along each one (the others at TAGP's values)
        from plotly.subplots import make_subplots

        fig = make_subplots(rows=1, cols=len(names), shared_yaxes=True, subplot_titles=[_esc(n) for n in names])
        at = tuple(tp.get(n) for n in names)
        for c, (n, (xs, xtype)) in enumerate(zip(names, axes), 1):
            ys = [mean.get(at[:c - 1] + (v,) + at[c:]) for v in grid[n]]
            fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines+markers", name=_esc(n), showlegend=False), row=1, col=c)
            fig.add_trace(go.Scatter(x=[_axis_value(at[c - 1], xtype)], y=[mean.get(at)], mode="markers",
                                     marker={"symbol": "x", "size": 12, "color": "red"}, name="TAGP",
                                     showlegend=c == 1), row=1, col=c)
            fig.update_xaxes(type=xtype, row=1, col=c)
        fig.update_layout(title=_esc(f"{tune['method']}: mean total RMSE over {len(seqs)} sequences, "
                                     "each parameter varied with the others at the TAGP"),
                          yaxis_title="deg", height=420)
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


def build_context(sources: list[Source]) -> dict:
    """Everything the template shows (plain data: strings are escaped by the template)."""
    rows = _all_rows(sources)
    boards = []
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        rs = [r for r in rows if r["dataset"] == ds]
        boards.append(_leaderboard(rs, f"dataset {ds}"))
        for g in dict.fromkeys(g for r in rs for g in r.get("groups", []) or []):
            boards.append(_leaderboard([r for r in rs if g in (r.get("groups") or [])], f"dataset {ds} · group {g}"))
    figures = []
    series = [(name, s) for src in sources for name, s in src.series.items() if s]
    for i, (name, s) in enumerate(series):
        figures.append({"id": f"err-{i}", "title": name, "figure": _error_figure(name, s)})
    overall = _leaderboard(rows, "all inputs")
    consistency = [e for e in overall["entries"]]
    for e in consistency:
        rs = [r for r in rows if _label(r) == e["method"] and not r.get("error")]
        e["cov"] = _mean(_num(r.get("mean_cov_trace_rad2")) for r in rs)
    cons_fig = None
    if any(e.get("nees") is not None for e in consistency):
        cons_fig = {"id": "consistency", "figure": _consistency_figure(overall)}
    tunes = [_tune_section(src, i) for i, src in enumerate(s for s in sources if s.kind == "tune")]
    failed = [r for r in rows if r.get("error")]
    return {"boards": boards, "tables": _trial_tables(rows), "error_figures": figures, "consistency": consistency,
            "consistency_figure": cons_fig, "tunes": tunes, "provenance": [_provenance(s) for s in sources],
            "failed": failed, "inputs": [s.path for s in sources],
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
    return env.get_template("report.html.j2").render(
        **context, plotly_js=jinja2.utils.markupsafe.Markup(plotly_js),
        figures_json=jinja2.utils.markupsafe.Markup(json_for_html(
            {f["id"]: f["figure"] for f in context["error_figures"]}
            | ({context["consistency_figure"]["id"]: context["consistency_figure"]["figure"]}
               if context["consistency_figure"] else {})
            | {f"tune-{t['index']}-{j}": fig for t in context["tunes"] for j, fig in enumerate(t["figures"])})))


def write_report(inputs: list, out_dir: str | Path) -> Path:
    """Write ``out_dir/index.html`` from ``inputs`` (paths or :class:`Source` objects); returns its path."""
    sources = [s if isinstance(s, Source) else load_source(s) for s in inputs]
    if not sources:
        raise ValueError("report: no inputs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    page = out / "index.html"
    page.write_text(render(build_context(sources)), encoding="utf-8")
    return page


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="an HTML report (leaderboards, per-trial tables, plots, provenance) from results",
        description="Write a static, self-contained HTML report (works from file:// offline) of bench JSON "
                    "files, results stores (.jsonl) and tune JSON files. pip install 'fgfusion[report]'.")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="bench JSON, results store (.jsonl) or tune JSON")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="directory for index.html")
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    try:
        import jinja2  # noqa: F401
        import plotly  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(f"fgfusion report needs {exc.name}: pip install 'fgfusion[report]'") from None
    page = write_report(args.inputs, args.out)
    print(f"wrote {page}")
    return 0
