"""BROAD's tuning protocol (Laidig et al. 2021): a parameter grid per method, every grid point on
every sequence, then

* **TAGP** (trial-agnostic good parameters): the one grid point with the lowest mean total RMSE
  over the sequences — what a user without the truth of a new recording would pick;
* **TOPT** (trial-optimal parameters): each sequence's own best grid point (a lower bound: it
  needs the truth).

With a split the TAGP point is chosen on the development part and scored on the held-out part
(the honest protocol: a grid that picks on the same trials it reports flatters the method).
Runs go through :mod:`fgfusion.parallel` (in process, or on a Dask cluster), with the results
store and resume of the bench.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from . import estimators
from .commands import add_command, output_file
from .parallel import Engine, run_runs
from .registry import parse_value
from .store import ResultStore

__all__ = ["parse_grid", "grid_points", "split_sequences", "TuneResult", "tune", "format_tune",
           "compare_reference", "format_comparison"]

ANGLES = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")


def parse_grid(text: str) -> dict[str, list]:
    """``"Kp=0.02:2:0.02,Ki=0:0.004:0.0001"`` -> ``{"Kp": [0.02, ..., 2.0], "Ki": [...]}``.

    ``START:STOP:STEP`` includes STOP when it lies on the grid (BROAD's ``np.arange(start, stop +
    ε, step)``, values rounded to 10 digits so that 0.07 prints as 0.07); a single value is a
    fixed parameter; ``a/b/c`` lists values (numbers, booleans or words)."""
    out: dict[str, list] = {}
    if not text or not text.strip():
        raise ValueError("grid: empty; expected NAME=START:STOP:STEP[,NAME=...]")
    for item in text.split(","):
        name, sep, spec = item.partition("=")
        name, spec = name.strip(), spec.strip()
        if not sep or not name or not spec:
            raise ValueError(f"grid item {item!r}: expected NAME=START:STOP:STEP, NAME=VALUE or NAME=A/B/C")
        if name in out:
            raise ValueError(f"grid: {name!r} given twice")
        if ":" in spec:
            parts = spec.split(":")
            if len(parts) != 3:
                raise ValueError(f"grid {name}={spec}: expected START:STOP:STEP (three numbers)")
            try:
                start, stop, step = (float(p) for p in parts)
            except ValueError:
                raise ValueError(f"grid {name}={spec}: START, STOP and STEP must be numbers") from None
            if not step > 0 or stop < start or not all(map(math.isfinite, (start, stop, step))):
                raise ValueError(f"grid {name}={spec}: expected STEP > 0 and STOP >= START")
            n = int(math.floor((stop - start) / step + 1e-9)) + 1
            if n > 100_000:
                raise ValueError(f"grid {name}={spec}: {n} values; more than 100000 is surely a typo")
            is_int = all(p.strip().lstrip("+-").isdigit() for p in parts)
            vals = [start + i * step for i in range(n)]
            out[name] = [int(round(v)) for v in vals] if is_int else [round(v, 10) for v in vals]
        else:
            out[name] = [parse_value(v.strip()) for v in spec.split("/")]
    return out


def grid_points(grid: dict[str, list]) -> list[dict]:
    """Every combination, the first parameter varying slowest (BROAD's result-matrix order)."""
    names = list(grid)
    return [dict(zip(names, combo)) for combo in itertools.product(*(grid[n] for n in names))]


def split_sequences(names: list[str], part: str) -> tuple[list[str], list[str]]:
    """(development, held-out). ``part``: ``half`` — every other sequence in name order, starting
    with the first (BROAD's trials are numbered by group, so both halves cover the groups);
    ``other-half`` — the complement; or ``A+B+...`` — the development sequences by name prefix."""
    order = sorted(names)
    if part in ("half", "other-half"):
        dev = order[0::2] if part == "half" else order[1::2]
    else:
        prefixes = [p for p in part.replace(",", "+").split("+") if p]
        if not prefixes:
            raise ValueError(f"split {part!r}: expected half, other-half or NAME+NAME+...")
        dev = [n for n in order if any(n.startswith(p) for p in prefixes)]
        unknown = [p for p in prefixes if not any(n.startswith(p) for n in order)]
        if unknown:
            raise ValueError(f"split: {', '.join(unknown)} match no sequence; sequences: {', '.join(order)}")
    held = [n for n in order if n not in dev]
    if not dev or not held:
        raise ValueError(f"split {part!r}: both parts need a sequence (development {len(dev)}, "
                         f"held out {len(held)})")
    return dev, held


@dataclass
class TuneResult:
    method: str
    fixed: dict
    grid: dict[str, list]
    points: list[dict]
    sequences: list[str]
    table: np.ndarray  # (sequence, point, angle) RMSE deg; NaN where the run failed
    errors: list[str]
    rows: list[dict]
    meta: dict
    split: tuple[list[str], list[str]] | None = None

    def _idx(self, names):
        return [self.sequences.index(n) for n in names]

    def tagp(self, names: list[str] | None = None) -> dict:
        """The grid point with the lowest mean total RMSE over ``names`` (default: all); points
        that failed on any of them are not candidates."""
        names = self.sequences if names is None else names
        sub = self.table[self._idx(names)]
        mean = sub.mean(axis=0)  # NaN wherever a sequence failed
        if np.all(np.isnan(mean[:, 0])):
            raise RuntimeError(f"tune {self.method}: no grid point ran on every sequence")
        k = int(np.nanargmin(mean[:, 0]))
        return {"params": self.points[k], "index": k, "mean_total_rmse_deg": float(mean[k, 0]),
                "mean_heading_rmse_deg": float(mean[k, 1]), "mean_inclination_rmse_deg": float(mean[k, 2]),
                "sequences": list(names)}

    def topt(self) -> dict[str, dict]:
        out = {}
        for i, name in enumerate(self.sequences):
            tot = self.table[i, :, 0]
            if np.all(np.isnan(tot)):
                out[name] = {"params": None, "total_rmse_deg": None}
                continue
            k = int(np.nanargmin(tot))
            out[name] = {"params": self.points[k], "index": k, "total_rmse_deg": float(tot[k]),
                         "heading_rmse_deg": float(self.table[i, k, 1]),
                         "inclination_rmse_deg": float(self.table[i, k, 2])}
        return out

    def mean_at(self, k: int, names: list[str]) -> float:
        return float(self.table[self._idx(names), k, 0].mean())

    def to_json(self) -> dict:
        from .fingerprints import jsonable

        grid_rows = []
        for r in self.rows:
            params = {k: v for k, v in (r.get("params") or {}).items() if k in self.grid}
            grid_rows.append({"sequence": r["sequence"], "params": params,
                              **{a: r.get(a) for a in ANGLES}, "error": r.get("error")})
        out = {"method": self.method, "fixed_params": self.fixed, "grid_values": self.grid,
               "grid": grid_rows, "topt": self.topt(), "meta": self.meta}
        if self.split is None:
            out["tagp"] = self.tagp()
        else:
            dev, held = self.split
            t = self.tagp(dev)
            best_held = self.tagp(held)
            out["tagp"] = t
            out["split"] = {"development": dev, "held_out": held,
                            "held_out_mean_total_rmse_deg": self.mean_at(t["index"], held),
                            "held_out_best": best_held}
        return jsonable(out)


def tune(method_spec: str, specs: list[str], grid: dict[str, list], *, workers: int | None = None,
         scheduler: str | None = None, security=None, split: str | None = None, store: str | None = None,
         resume: bool = False, calibration: str | None = None, slam: str | None = None,
         chunk: int | None = None, progress: bool | None = None) -> TuneResult:
    """Run ``method_spec`` (``NAME[:fixed=value,...]``) at every grid point on every sequence."""
    (name, fixed), *rest = estimators.parse_method_list(method_spec)
    if rest or name in estimators.PRESETS:
        raise ValueError(f"tune takes one method, got {method_spec!r}")
    clash = sorted(set(fixed) & set(grid))
    if clash:
        raise ValueError(f"tune {name}: {', '.join(clash)} both fixed in the method spec and in --grid")
    _check_grid_names(name, grid)
    points = grid_points(grid)
    runs = [(name, {**fixed, **p}) for p in points]
    st = ResultStore(store, rows=resume) if store else None  # (without --resume: append only)
    with Engine(workers, scheduler, security=security) as engine:
        res = run_runs(specs, runs, engine=engine, calibration=calibration, slam=slam, store=st, resume=resume,
                       chunk=chunk, euler=False, progress=progress)
    seq_names = [n for _, n, _ in res.sequences]
    if len(set(seq_names)) != len(seq_names):
        raise ValueError("tune: two sequences share a name; give each dataset once")
    table = np.full((len(seq_names), len(points), len(ANGLES)), np.nan)
    errors = []
    for j, r in enumerate(res.rows):
        i, k = divmod(j, len(points))
        if r.get("error"):
            errors.append(f"{r['sequence']} {points[k]}: {r['error']}")
            continue
        table[i, k] = [np.nan if r.get(a) is None else r[a] for a in ANGLES]
    result = TuneResult(name, fixed, grid, points, seq_names, table, errors, res.rows, res.meta)
    if split:
        result.split = split_sequences(seq_names, split)
    return result


def compare_reference(res: TuneResult, path) -> dict:
    """Our grid against BROAD's own (``results_<method>.mat``): the grid's parameters pair with the
    file's ``param_names`` in order (e.g. ``k_p, k_i`` with ``Kp, Ki``), values matched to 1e-9.
    Returns the worst absolute difference over every shared (trial, point, angle) cell and both
    TAGPs over the shared trials — the reference's restricted to the trials we ran (BROAD's file
    holds 39 trials) and ours."""
    from .io.broad import read_reference_results

    names, values, grids = read_reference_results(path)
    ours = list(res.grid)
    if len(ours) != len(names):
        raise ValueError(f"reference {path}: {len(names)} parameters ({', '.join(names)}); the grid has "
                         f"{len(ours)} ({', '.join(ours)})")
    # grid point -> index tuple in the reference's arrays (None where the reference has no such value)
    ref_index = []
    for p in res.points:
        idx = []
        for ours_name, ref_name in zip(ours, names):
            hit = np.flatnonzero(np.abs(values[ref_name] - float(p[ours_name])) < 1e-9)
            idx.append(int(hit[0]) if hit.size else None)
        ref_index.append(None if None in idx else tuple(idx))
    shared = [n for n in res.sequences if n in grids["total_rmse_deg"]]
    if not shared:
        raise ValueError(f"reference {path}: none of the sequences is one of its trials")
    pts = [k for k, ix in enumerate(ref_index) if ix is not None]
    if not pts:
        raise ValueError(f"reference {path}: no grid point is on the reference's grid")
    worst, where, cells = 0.0, None, 0
    ref_table = np.empty((len(shared), len(pts), len(ANGLES)))
    for i, n in enumerate(shared):
        si = res.sequences.index(n)
        for j, k in enumerate(pts):
            for a, m in enumerate(ANGLES):
                r = float(grids[m][n][ref_index[k]])
                ref_table[i, j, a] = r
                d = abs(res.table[si, k, a] - r)
                cells += 1
                if not d <= worst:  # NaN (a failed run) counts as the worst
                    worst, where = d, (n, res.points[k], m)
    ref_mean = ref_table[:, :, 0].mean(axis=0)
    ours_mean = res.table[[res.sequences.index(n) for n in shared]][:, pts, 0].mean(axis=0)
    jr, jo = int(np.argmin(ref_mean)), int(np.nanargmin(ours_mean))
    return {"reference": str(path), "trials": shared, "points": len(pts), "cells": cells,
            "worst_abs_diff_deg": float(worst),
            "worst_at": None if where is None else {"sequence": where[0], "params": where[1], "metric": where[2]},
            "reference_tagp": {"params": res.points[pts[jr]], "mean_total_rmse_deg": float(ref_mean[jr])},
            "our_tagp": {"params": res.points[pts[jo]], "mean_total_rmse_deg": float(ours_mean[jo])},
            "same_tagp": jr == jo}


def format_comparison(c: dict) -> str:
    w = c["worst_at"]
    at = f" ({w['sequence']} {_fmt_params(w['params'])} {w['metric']})" if w else ""
    return (f"vs reference {c['reference']}: {len(c['trials'])} shared trials x {c['points']} points, "
            f"{c['cells']} cells: worst |difference| {c['worst_abs_diff_deg']:.4f}°{at}\n"
            f"reference TAGP over the shared trials: {_fmt_params(c['reference_tagp']['params'])} "
            f"({c['reference_tagp']['mean_total_rmse_deg']:.3f}°); ours: {_fmt_params(c['our_tagp']['params'])} "
            f"({c['our_tagp']['mean_total_rmse_deg']:.3f}°) -> {'same' if c['same_tagp'] else 'DIFFERENT'}")


def _check_grid_names(name: str, grid: dict) -> None:
    import inspect

    func = estimators.METHODS[name].load()
    params = inspect.signature(func).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    accepted = list(params)[1:]
    unknown = [g for g in grid if g not in accepted]
    if unknown:
        raise ValueError(f"tune {name}: unknown parameter(s) {', '.join(unknown)} in --grid; "
                         f"accepted: {', '.join(accepted)}")


def _fmt_params(p: dict | None) -> str:
    if p is None:
        return "-"
    return ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def format_tune(res: TuneResult) -> str:
    """BROAD's per-trial table: TOPT (own best point and its error) next to the error at TAGP."""
    dev, held = res.split if res.split else (res.sequences, [])
    t = res.tagp(dev)
    topt = res.topt()
    k = t["index"]
    head = ["sequence", "part", "TOPT params", "TOPT total°", "TAGP total°", "head°", "incl°"]
    cells = [head]
    for i, name in enumerate(res.sequences):
        part = ("dev" if name in dev else "held-out") if res.split else ""
        o = topt[name]
        cells.append([name, part, _fmt_params(o["params"]),
                      "-" if o["total_rmse_deg"] is None else f"{o['total_rmse_deg']:.3f}",
                      *(f"{res.table[i, k, a]:.3f}" if not np.isnan(res.table[i, k, a]) else "failed"
                        for a in range(3))])
    if not res.split:
        head.remove("part")
        for c in cells[1:]:
            del c[1]
    widths = [max(len(c[j]) for c in cells) for j in range(len(head))]
    lines = []
    for r, c in enumerate(cells):
        lines.append("  ".join(x.ljust(w) if j < len(head) - 4 else x.rjust(w)
                               for j, (x, w) in enumerate(zip(c, widths))).rstrip())
        if r == 0:
            lines.append("  ".join("-" * w for w in widths))
    n_pts, n_seq = len(res.points), len(res.sequences)
    lines.append("")
    lines.append(f"{res.method}: {n_pts} grid points x {n_seq} sequences = {n_pts * n_seq} runs"
                 + (f", {len(res.errors)} failed" if res.errors else ""))
    topt_mean = np.mean([topt[n]["total_rmse_deg"] for n in dev if topt[n]["total_rmse_deg"] is not None])
    where = f"the {len(dev)} development sequences" if res.split else f"all {n_seq} sequences"
    lines.append(f"TAGP over {where}: {_fmt_params(t['params'])}  mean total {t['mean_total_rmse_deg']:.3f}°"
                 f" (heading {t['mean_heading_rmse_deg']:.3f}°, inclination {t['mean_inclination_rmse_deg']:.3f}°);"
                 f" mean TOPT {topt_mean:.3f}°")
    if res.split:
        b = res.tagp(held)
        lines.append(f"held out ({len(held)} sequences): at the development TAGP {res.mean_at(k, held):.3f}°; "
                     f"their own TAGP {_fmt_params(b['params'])} would give {b['mean_total_rmse_deg']:.3f}°")
    for e in res.errors[:5]:
        lines.append(f"failed: {e}")
    if len(res.errors) > 5:
        lines.append(f"... and {len(res.errors) - 5} more failed runs")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI

def register(sub) -> None:
    from .cli import add_engine_options

    p = add_command(sub, "tune", cmd_tune, "BROAD's tuning protocol: a parameter grid, TAGP and TOPT")
    p.add_argument("method", metavar="METHOD", help="NAME[:fixed=value,...], e.g. madgwick or mahony:use_mag=false")
    p.add_argument("--dataset", action="append", required=True, metavar="SPEC", help="KIND:PATH[:...] (repeatable)")
    p.add_argument("--grid", required=True, metavar="NAME=START:STOP:STEP[,...]",
                   help="grid per parameter (STOP included; NAME=VALUE fixes one, NAME=A/B/C lists values)")
    p.add_argument("--split", metavar="PART",
                   help="choose TAGP on a development part, score it on the rest: half, other-half or "
                        "NAME+NAME+... (the development sequences by name prefix)")
    p.add_argument("--chunk", type=int, metavar="N", help="grid points per task (default: ~20 tasks per worker)")
    p.add_argument("--json", metavar="FILE", type=output_file, help="write grid rows, tagp and topt as JSON")
    p.add_argument("--reference", metavar="FILE.mat",
                   help="compare with BROAD's own grid results (reference_results/results_<method>.mat)")
    p.add_argument("--calibration", metavar="FILE", help="sensor characterisation (methods that take one)")
    p.add_argument("--slam", metavar="FILE", help="SLAM trajectory for the sequences")
    add_engine_options(p)


def cmd_tune(args) -> int:
    """Run a method at every grid point on every sequence; print the trial-agnostic best point
    (TAGP: lowest mean total RMSE) and each sequence's own best (TOPT), as BROAD's paper defines
    them."""
    import json
    from pathlib import Path

    if args.chunk is not None and args.chunk < 1:
        raise ValueError(f"--chunk: expected a positive integer, got {args.chunk}")
    res = tune(args.method, args.dataset, parse_grid(args.grid), workers=args.workers, scheduler=args.scheduler,
               security=args.security, split=args.split, store=args.store, resume=args.resume, calibration=args.calibration,
               slam=args.slam, chunk=args.chunk)
    print(format_tune(res))
    out = res.to_json()
    if args.reference:
        comp = compare_reference(res, args.reference)
        print(format_comparison(comp))
        out["reference_comparison"] = comp
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"\nwrote {args.json}")
    return 1 if res.errors else 0
