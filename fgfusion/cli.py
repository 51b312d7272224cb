"""``fgfusion`` command line: parsing and printing only (the work is in the library).

Subcommands: ``bench``, ``run``, ``methods``, ``datasets``, and those registered by feature
modules (``calibrate``, ``view``, ``record``, ``device``). Errors on bad input (ValueError, OSError,
RuntimeError) are one line on stderr and exit code 2; any other exception is a programming error:
one line naming its type, exit code 1. ``--debug`` shows the traceback of either.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from pathlib import Path

from . import __version__, bench, datasets, estimators
from .commands import add_command, output_file

# feature modules that add subcommands through register(subparsers)
_FEATURE_MODULES = ["fgfusion.calibrate_cli", "fgfusion.viz.cli", "fgfusion.device.cli", "fgfusion.slam_cli", "fgfusion.tune",
                    "fgfusion.report"]


def _add_common_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--slam", metavar="FILE",
                   help="use this SLAM trajectory (TUM, OpenVINS TUM+cov, EuRoC csv) as the SLAM stream")
    p.add_argument("--slam-pose", choices=bench.SLAM_POSES, default="unknown",
                   help="what the --slam poses are of: the IMU 'body' (VIO systems), the 'camera', or "
                        "'unknown' (default: the camera-to-IMU rotation is estimated and reported)")
    p.add_argument("--camera-calib", metavar="YAML",
                   help="camera-to-IMU calibration for camera poses: a Kalibr camchain-imucam.yaml or an "
                        "ASL sensor.yaml (T_BS)")
    p.add_argument("--calibration", metavar="FILE",
                   help="sensor characterisation written by `fgfusion calibrate` (for methods that take one)")
    # not --calib: argparse already reads that as an abbreviation of --calibration
    p.add_argument("--mag-calib", metavar="FILE",
                   help="magnetometer calibration from `fgfusion calibrate --mag`, applied to the data for "
                        "every method (the dataset option mag_calib=FILE does the same)")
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

    b = add_command(sub, "bench", cmd_bench, "run methods on datasets and print the error table")
    b.add_argument("--dataset", action="append", metavar="SPEC",
                   help=f"KIND:PATH[:key=value,...] (repeatable; default {datasets.DEFAULT_SPEC})")
    b.add_argument("--methods", default="default", metavar="LIST",
                   help="comma-separated methods or presets (%s); options as NAME:key=value, "
                        "use ';' between methods when options contain commas (default: default)"
                        % ", ".join(f"{k}" for k in estimators.PRESETS))
    b.add_argument("--json", metavar="FILE", type=output_file, help="write {rows, meta} as JSON")
    b.add_argument("--group-by", choices=["broad"], help="print the mean per group (BROAD's groups)")
    b.add_argument("--fail-fast", action="store_true", help="stop at the first method that fails")
    b.add_argument("--report", metavar="DIR",
                   help="write an HTML report (DIR/index.html, with error-over-time plots) and its data "
                        "(DIR/report-data.json); pip install 'fgfusion[report]'")
    add_engine_options(b)
    _add_common_run_options(b)

    r = add_command(sub, "run", cmd_run, "run one method on one sequence and write its track")
    r.add_argument("--dataset", default=datasets.DEFAULT_SPEC, metavar="SPEC")
    r.add_argument("--method", default="ahrs-ekf", metavar="NAME[:key=value,...]")
    r.add_argument("--out", metavar="FILE", type=output_file,
                   help="write the estimate: .txt/.tum TUM (t x y z qx qy qz qw), .csv (quaternion, 3x3 "
                        "covariance, gyro bias), .bag ROS 1, a folder name or .mcap ROS 2 "
                        "(PoseWithCovarianceStamped)")
    r.add_argument("--out-format", choices=["tum", "csv", "rosbag1", "rosbag2"],
                   help="the --out format when the suffix does not say it")
    _add_common_run_options(r)

    add_command(sub, "methods", cmd_methods, "list the methods and presets")
    d = add_command(sub, "datasets", cmd_datasets, "list the dataset kinds, or inspect a bag / CSV file")
    d.add_argument("--inspect", metavar="PATH",
                   help="a ROS bag: its topics, types, counts, rates and roles; a CSV file: the column "
                        "mapping and units the csv kind would choose")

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


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """The engine and results-store options shared by bench and tune (fgfusion.parallel)."""
    g = p.add_argument_group("engine (pip install 'fgfusion[parallel]' for --workers/--scheduler)")
    g.add_argument("--workers", type=int, metavar="N",
                   help="run the tasks on a local Dask cluster of N worker processes")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the tasks on a running Dask cluster (tls://host:8786 with --security beyond "
                        "this machine; tcp://127.0.0.1:8786); see docs/cli.md")
    g.add_argument("--security", metavar="FILE.yaml",
                   help="TLS for a tls:// --scheduler: Dask's configuration format (distributed.comm.tls: "
                        "ca-file, client cert and key)")
    g.add_argument("--store", metavar="FILE.jsonl",
                   help="append every finished row to this results store (JSON lines)")
    g.add_argument("--resume", action="store_true",
                   help="skip the runs already in --store (rows without error)")


def _bench_engine(args, specs, methods) -> int:
    from . import parallel

    if args.rerun or args.plots:
        raise ValueError("--rerun/--plots keep the tracks: run them without --workers/--scheduler/--store")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: expected a positive integer, got {args.workers}")
    result = parallel.bench_parallel(specs, methods, workers=args.workers, scheduler=args.scheduler,
                                     security=args.security, store=args.store, resume=args.resume, calibration=args.calibration,
                                     slam=(args.slam, args.slam_pose, args.camera_calib) if args.slam else None,
                                     fail_fast=args.fail_fast)
    print(bench.format_report(result, args.group_by))
    if args.store:
        print(f"\nresults store: {args.store} ({result.meta['resumed_rows']} rows resumed)")
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=1))
        print(f"\nwrote {args.json}")
    if args.report:
        _write_report(args.report, result, {})
    return 1 if any(r.get("error") for r in result.rows) else 0


def _specs(args, specs: list[str]) -> list[str]:
    if getattr(args, "mag_calib", None):
        return [datasets.with_option(s, "mag_calib", args.mag_calib) for s in specs]
    return specs


def _write_report(out_dir: str, result, series: dict) -> None:
    """``--report DIR``: the bench's data (rows, meta, error series) and its HTML report."""
    from . import report

    data = {**result.to_json(), "series": series}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report-data.json").write_text(json.dumps(data, allow_nan=False))
    page = report.write_report([report.Source(str(out / "report-data.json"), "bench", rows=data["rows"],
                                              meta=data["meta"], series=series)], out)
    print(f"\nreport: {page}  (data: {out / 'report-data.json'})")


def cmd_bench(args) -> int:
    """Run methods on datasets, score them against the truth, print a table."""
    specs = _specs(args, args.dataset or [datasets.DEFAULT_SPEC])
    methods = estimators.parse_method_list(args.methods)
    if args.workers is not None or args.scheduler or args.security or args.store or args.resume:
        return _bench_engine(args, specs, methods)
    seqs = bench.load_sequences(specs, slam_file=args.slam, slam_pose=args.slam_pose,
                                 camera_calib=args.camera_calib)
    keep = bool(args.rerun or args.plots or args.report)
    result = bench.run_bench(seqs, methods, calibration=args.calibration, keep_tracks=keep,
                             fail_fast=args.fail_fast)
    result.meta["datasets"] = specs
    print(bench.format_report(result, args.group_by))
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_json(), indent=1))
        print(f"\nwrote {args.json}")
    if args.report:
        from .report import error_series
        series = {s.name: error_series(s, result.tracks.get(s.name, {})) for s in seqs}
        _write_report(args.report, result, {k: v for k, v in series.items() if v})
    if keep:
        _log_outputs(args, seqs, result.tracks)
        if args.plots and args.group_by:
            from .viz.figures import plot_group_bars
            plot_group_bars(args.plots, result.rows)
    failed = [r for r in result.rows if r.get("error")]
    return 1 if failed else 0


def cmd_run(args) -> int:
    """Run one method on one sequence; write the track as a TUM trajectory."""
    (name, params), *rest = estimators.parse_method_list(args.method)
    if rest or name in estimators.PRESETS:
        raise ValueError("run takes one method; use bench for several")
    seqs = bench.load_sequences(_specs(args, [args.dataset]), slam_file=args.slam, slam_pose=args.slam_pose,
                                 camera_calib=args.camera_calib)
    if len(seqs) != 1:
        raise ValueError(f"{args.dataset} holds {len(seqs)} sequences; run takes one (use bench, or name one)")
    result = bench.run_bench(seqs, [(name, params)], calibration=args.calibration, keep_tracks=True,
                             fail_fast=True)
    print(bench.format_report(result))
    track = result.tracks[seqs[0].name][name]
    if args.out:
        from .io.estimate import write_estimate
        path, fmt = write_estimate(args.out, track, format=args.out_format, note=f"{name} on {seqs[0].name}")
        what = {"tum": "TUM order t x y z qx qy qz qw", "csv": "CSV t, q wxyz, 3x3 cov, gyro bias, valid",
                "rosbag1": "ROS 1 bag, PoseWithCovarianceStamped on /fgfusion/orientation",
                "rosbag2": "ROS 2 bag, PoseWithCovarianceStamped on /fgfusion/orientation"}[fmt]
        print(f"wrote {path} ({len(track)} poses, {what}, frame {track.frame})")
    _log_outputs(args, seqs, result.tracks)
    return 0


def cmd_methods(args) -> int:
    """List the methods (name, summary, the pip extra they need) and the presets."""
    width = max(len(n) for n in estimators.METHODS)
    for e in estimators.METHODS.values():
        extra = f"  [extra: {e.extra}]" if e.extra else ""
        print(f"{e.name.ljust(width)}  {e.summary}{extra}")
    print("\npresets:")
    for k, v in estimators.PRESETS.items():
        print(f"  {k}: {', '.join(v)}")
    return 0


def _inspect(path: str) -> int:
    p = Path(path)
    if p.suffix.lower() in (".csv", ".txt") and p.is_file():
        seq = datasets.load(f"csv:{path}")[0]
        m = seq.meta
        print(f"{path}: {len(seq.imu)} samples, {seq.imu.rate_hz:.2f} Hz, {seq.duration_s:.1f} s ({m['columns_how']})")
        for role in ("t", "gyr", "acc", "mag"):
            if role in m["columns"]:
                unit = m["units"].get("time" if role == "t" else role, "")
                print(f"  {role:4s} {m['columns'][role]}  unit {unit}")
        rep = m["repairs"]["imu"]
        print("  repairs: " + ", ".join(f"{k} {rep[k]}" for k in ("masked", "dropped_invalid", "dropped_repeated",
                                                                   "reordered", "bad_stamps", "gaps")))
        for k, n in rep.get("not_measured", {}).items():
            slow = rep.get("slower", {}).get(k)
            how = f" (logged at {slow['rate_hz']:.3g} Hz: resampled between its samples)" if slow else ""
            print(f"  {k} not measured at {n} samples{how}")
        for w in m["unit_warnings"]:
            print(f"  warning: {w}")
        return 0
    from .io.rosbag import inspect
    rows = inspect(path)
    cells = [["topic", "type", "count", "rate Hz", "role"]] + [
        [r["topic"], r["type"], str(r["count"]), "-" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}", r["role"]]
        for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(5)]
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths)).rstrip())
    print("\nrates from the bag's receive times; the rosbag kind uses the header stamps. Frames: REP 103 "
          "(bodies FLU, world ENU; nav=NAME names another world)")
    return 0


def cmd_datasets(args) -> int:
    """List the dataset kinds (KIND:PATH[:key=value,...]), or inspect a ROS bag or CSV file."""
    if getattr(args, "inspect", None):
        return _inspect(args.inspect)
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
    except (ValueError, OSError, RuntimeError) as exc:
        # the user's mistakes (bad spec, option, value, missing file or optional package) and the
        # data's: one line. Anything else (TypeError, KeyError, ...) is a bug: said so, below.
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"fgfusion: error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 — a bug: still one line, named as one, exit code 1
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else ""
        print(f"fgfusion: internal error: {type(exc).__name__}: {msg} (a bug; run with --debug for "
              "the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
