"""``fgfusion view`` and ``fgfusion plots``: parsing and printing only (the work is in
:mod:`fgfusion.viz.rerun_bridge` and :mod:`fgfusion.viz.figures`)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from ..commands import add_command
from ..network import is_loopback
from ._common import has_display, start_viewer, viewer_env
from ._common import viewer_command as _viewer_command

RERUN_PIN = "rerun-sdk==0.41.0"


def register(subparsers) -> None:
    v = add_command(subparsers, "view", cmd_view, "open a rerun recording (.rrd) in the viewer, or say how to")
    v.add_argument("file", metavar="FILE.rrd")
    v.add_argument("--summary", action="store_true",
                   help="print the entities, their sample counts and time spans (no viewer needed)")
    v.add_argument("--web", action="store_true",
                   help="serve the file to a browser (rerun --web-viewer); blocks until interrupted")
    v.add_argument("--web-port", type=int, default=9090, metavar="PORT", help="web viewer port (default 9090)")
    v.add_argument("--grpc-port", type=int, default=9876, metavar="PORT",
                   help="port of the viewer's data server that the web page connects to (default 9876)")
    v.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                   help="address the web viewer listens on (default 127.0.0.1: this machine only; "
                        "0.0.0.0 or :: shares the recording with the whole network, without authentication)")

    p = add_command(subparsers, "plots", cmd_plots, "bar chart per group and method from a bench JSON (PNG, PDF)")
    p.add_argument("json", metavar="BENCH.json")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the figures")
    p.add_argument("--metric", action="append", metavar="KEY",
                   help="row key to plot (repeatable; default total_rmse_deg)")
    p.add_argument("--formats", default="png,pdf", metavar="LIST", help="comma-separated (default png,pdf)")


def _how_to(path: Path, reason: str) -> str:
    name = path.name
    return (f"fgfusion view: {reason}\n"
            f"To look at {path}:\n"
            f"  * on a machine with a display: copy the file there, then\n"
            f"      pip install {RERUN_PIN}\n"
            f"      rerun {name}\n"
            f"  * or serve it to a browser from here and forward the ports, e.g.\n"
            f"      fgfusion view {path} --web       (then ssh -L 9090:localhost:9090 -L 9876:localhost:9876 "
            f"HOST, open http://localhost:9090)\n"
            f"  * or list what it holds: fgfusion view {path} --summary")


def cmd_view(args) -> int:
    """Open a recording written by `--rerun FILE.rrd` in the rerun viewer. Without a display it
    prints how to open the file elsewhere and exits with code 1; --summary lists what the file
    holds without a viewer."""
    from .rerun_bridge import summarize

    path = Path(args.file)
    entities = summarize(str(path))  # raises FileNotFoundError / ValueError with the reason
    if args.summary:
        width = max((len(e["entity"]) for e in entities), default=6)
        print(f"{path}: {len(entities)} entities")
        for e in entities:
            span = "static" if e["t_min"] is None else f"{e['t_min']:.3f}..{e['t_max']:.3f} s"
            print(f"  {e['entity'].ljust(width)}  {e['rows']:>8d}  {span:>20}  {', '.join(e['components'])}")
        return 0
    cmd = _viewer_command()
    if cmd is None:
        print(_how_to(path, f"the rerun viewer is not installed (pip install {RERUN_PIN})"), file=sys.stderr)
        return 1
    if args.web:
        if not is_loopback(args.bind):
            print(f"fgfusion view: warning: --bind {args.bind} serves {path.name} to every machine that can reach "
                  f"this one, without authentication", file=sys.stderr)
        full = cmd + ["--web-viewer", "--bind", args.bind, "--web-viewer-port", str(args.web_port),
                      "--port", str(args.grpc_port), str(path)]
        print("serving: " + " ".join(full) + "   (Ctrl-C to stop)", flush=True)
        return subprocess.call(full, env=viewer_env())
    if not has_display():
        print(_how_to(path, "no display here (neither DISPLAY nor WAYLAND_DISPLAY is set)"), file=sys.stderr)
        return 1
    # a native viewer listens for SDK connections too: on this machine only
    start_viewer([str(path)])
    print(f"opened {path} in the rerun viewer")
    return 0


def cmd_plots(args) -> int:
    """Draw the per-group error bar chart (BROAD-style results) from the JSON that
    `fgfusion bench --json FILE` writes."""
    from .figures import plot_group_bars

    path = Path(args.json)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    rows = data.get("rows") if isinstance(data, dict) else data
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected {{'rows': [...]}} as written by `fgfusion bench --json`")
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    files = []
    for metric in args.metric or ["total_rmse_deg"]:
        files += plot_group_bars(args.out, rows, metric=metric, formats=formats)
    for f in files:
        print(f"wrote {f}")
    return 0


def main(argv: list[str] | None = None) -> int:  # for `python -m fgfusion.viz.cli`
    parser = argparse.ArgumentParser(prog="fgfusion-viz")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
