"""``fgfusion`` command line: parsing and printing only (the work is in the library).

Subcommands: ``bench``, ``run``, ``methods``, ``datasets``, and those registered by feature
modules (``calibrate``, ``view``, ``record``, ``device``). Errors on bad input are one line on
stderr and exit code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from pathlib import Path

from . import __version__, bench, datasets, estimators

# feature modules that add subcommands through register(subparsers)
_FEATURE_MODULES = ["fgfusion.calibration", "fgfusion.viz.cli", "fgfusion.device.cli"]


def _add_common_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slam", metavar="FILE",
                   help="use this SLAM trajectory (TUM, OpenVINS TUM+cov, EuRoC csv) as the SLAM stream")
    p.add_argument("--calibration", metavar="FILE",
                   help="sensor characterisation written by `fgfusion calibrate` (for methods that take one)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="log the run to a rerun recording")
    p.add_argument("--plots", metavar="DIR", help="write the thesis-style figures (PNG and PDF) here")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fgfusion",
        description="Attitude estimation fusing an IMU with monocular-SLAM orientation: the thesis's "
                    "Kalman filters, a GTSAM factor-graph smoother, and peers, benchmarked against truth.")
    parser.add_argument("--version", action="version", version=f"fgfusion {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    b = sub.add_parser("bench", help="run methods on datasets and print the error table",
                       description="Run methods on datasets, score them against the truth, print a table.")
    b.add_argument("--dataset", action="append", metavar="SPEC",
                   help=f"KIND:PATH[:key=value,...] (repeatable; default {datasets.DEFAULT_SPEC})")
    b.add_argument("--methods", default="default", metavar="LIST",
                   help="comma-separated methods or presets (%s); options as NAME:key=value, "
                        "use ';' between methods when options contain commas (default: default)"
                        % ", ".join(f"{k}" for k in estimators.PRESETS))
    b.add_argument("--json", metavar="FILE", help="write {rows, meta} as JSON")
    b.add_argument("--group-by", choices=["broad"], help="print the mean per group (BROAD's groups)")
    b.add_argument("--fail-fast", action="store_true", help="stop at the first method that fails")
    _add_common_run_options(b)
    b.set_defaults(func=cmd_bench)

    r = sub.add_parser("run", help="run one method on one sequence and write its track",
                       description="Run one method on one sequence; write the track as a TUM trajectory.")
    r.add_argument("--dataset", default=datasets.DEFAULT_SPEC, metavar="SPEC")
    r.add_argument("--method", default="ahrs-ekf", metavar="NAME[:key=value,...]")
    r.add_argument("--out", metavar="FILE", help="write the estimate as a TUM trajectory (t x y z qx qy qz qw)")
    _add_common_run_options(r)
    r.set_defaults(func=cmd_run)

    m = sub.add_parser("methods", help="list the methods and presets")
    m.set_defaults(func=cmd_methods)
    d = sub.add_parser("datasets", help="list the dataset kinds")
    d.set_defaults(func=cmd_datasets)

    for name in _FEATURE_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue  # feature not built into this checkout
            raise
        module.register(sub)
    return parser


def _log_outputs(args, seqs, tracks_by_seq) -> None:
    if getattr(args, "rerun", None):
        from .viz.rerun_bridge import log_run
        for i, seq in enumerate(seqs):
            path = Path(args.rerun)
            if len(seqs) > 1:
                path = path.with_name(f"{path.stem}-{i}{path.suffix or '.rrd'}")
            log_run(str(path), seq, tracks_by_seq.get(seq.name, {}))
            print(f"rerun recording: {path}  (open with: fgfusion view {path})")
    if getattr(args, "plots", None):
        from .viz.figures import plot_run
        for seq in seqs:
            outdir = Path(args.plots) / seq.name.replace(":", "_").replace("/", "_")
            files = plot_run(outdir, seq, tracks_by_seq.get(seq.name, {}))
            print(f"figures: {len(files)} files in {outdir}")


def cmd_bench(args) -> int:
    specs = args.dataset or [datasets.DEFAULT_SPEC]
    methods = estimators.parse_method_list(args.methods)
    seqs = bench.load_sequences(specs, slam_file=args.slam)
    keep = bool(args.rerun or args.plots)
    result = bench.run_bench(seqs, methods, calibration=args.calibration, keep_tracks=keep,
                             fail_fast=args.fail_fast)
    result.meta["datasets"] = specs
    print(bench.format_report(result, args.group_by))
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=1))
        print(f"\nwrote {args.json}")
    if keep:
        _log_outputs(args, seqs, result.tracks)
        if args.plots and args.group_by:
            from .viz.figures import plot_group_bars
            plot_group_bars(args.plots, result.rows)
    failed = [r for r in result.rows if r.get("error")]
    return 1 if failed else 0


def cmd_run(args) -> int:
    (name, params), *rest = estimators.parse_method_list(args.method)
    if rest or name in estimators.PRESETS:
        raise ValueError("run takes one method; use bench for several")
    seqs = bench.load_sequences([args.dataset], slam_file=args.slam)
    if len(seqs) != 1:
        raise ValueError(f"{args.dataset} holds {len(seqs)} sequences; run takes one (use bench, or name one)")
    result = bench.run_bench(seqs, [(name, params)], calibration=args.calibration, keep_tracks=True,
                             fail_fast=True)
    print(bench.format_report(result))
    track = result.tracks[seqs[0].name][name]
    if args.out:
        from .io.trajectory import write_tum
        write_tum(args.out, track)
        print(f"wrote {args.out} ({len(track)} poses, TUM order t x y z qx qy qz qw, frame {track.frame})")
    _log_outputs(args, seqs, result.tracks)
    return 0


def cmd_methods(args) -> int:
    width = max(len(n) for n in estimators.METHODS)
    for e in estimators.METHODS.values():
        extra = f"  [extra: {e.extra}]" if e.extra else ""
        print(f"{e.name.ljust(width)}  {e.summary}{extra}")
    print("\npresets:")
    for k, v in estimators.PRESETS.items():
        print(f"  {k}: {', '.join(v)}")
    return 0


def cmd_datasets(args) -> int:
    width = max(len(n) for n in datasets.KINDS)
    for e in datasets.KINDS.values():
        print(f"{e.name.ljust(width)}  {e.summary}")
    print(f"\nspec: KIND:PATH[:key=value,...]   default: {datasets.DEFAULT_SPEC}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("fgfusion: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, RuntimeError, TypeError, KeyError, OSError) as exc:
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"fgfusion: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
