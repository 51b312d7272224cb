"""``fgfusion record`` and ``fgfusion device emulate`` (parsing and printing only)."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

from ..commands import add_command, output_file
from . import protocol as p

RATES = sorted(p.FREQ_CODES)


def register(subparsers) -> None:
    r = add_command(subparsers, "record", cmd_record, "record an iNEMO V2 board to a log file (loads as inemo:FILE)")
    r.add_argument("--port", required=True, help="serial port (/dev/ttyACM0, COM3, or a pty path)")
    r.add_argument("--out", required=True, metavar="FILE", type=output_file, help="log file (appended to if it exists)")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    r.add_argument("--mode", choices=["raw", "calibrated"], default="raw",
                   help="raw: ADC values, scaled on the host (gyro 0.24 °/s resolution; default); "
                        "calibrated: the board's units (gyro in whole °/s)")
    r.add_argument("--rate", type=int, default=50, choices=RATES, metavar="HZ",
                   help=f"output rate, one of {RATES} (default 50)")
    r.add_argument("--no-mag", action="store_true", help="do not stream the magnetometer")
    r.add_argument("--protocol", choices=["inemo", "line"], default="inemo",
                   help="inemo: the iNEMO V2 binary protocol (default); line: CSV text lines "
                        "t,gx,gy,gz,ax,ay,az[,mx,my,mz] with a unit header (docs/device.md)")
    r.add_argument("--live", metavar="METHOD",
                   help="estimate orientation as samples arrive: ahrs-ekf[:key=value,...], fg-isam2, "
                        "fg-fixed-lag[:lag_s=3,rest_s=5,...] (the factor graph, IMU-only) or "
                        "window:METHOD[:...] (any registered method re-run on a sliding window)")
    r.add_argument("--rerun", metavar="FILE.rrd",
                   help="stream the live estimate to rerun (a .rrd path, 'spawn', or a rerun+http URL)")
    r.add_argument("--stall-timeout", type=float, default=2.0, metavar="S",
                   help="reopen the port after S seconds without data (default 2)")
    r.add_argument("--quiet", action="store_true", help="no progress line on stderr")

    d = add_command(subparsers, "device", cmd_device, "device tools (an emulated iNEMO board)")
    dsub = d.add_subparsers(dest="device_command", metavar="SUBCOMMAND")
    e = add_command(dsub, "emulate", cmd_emulate, "run an emulated iNEMO V2 board on a pseudo-terminal")
    e.add_argument("--faults", default="", metavar="SPEC",
                   help="e.g. garbage=2,drop=0.01,dup=0.005,truncate=0.001,stall=120:3;300:1,"
                        "disconnect=200:2 (garbage bursts per minute; stall/disconnect START_S:DURATION_S)")
    e.add_argument("--seed", type=int, default=0, help="motion and fault seed (default 0)")
    e.add_argument("--speed", type=float, default=1.0, help="board clock / wall clock (default 1)")
    e.add_argument("--duration", type=float, metavar="S", help="stop after S board seconds")
    e.add_argument("--motion-s", type=float, default=600.0, metavar="S",
                   help="length of the simulated motion, looped (default 600)")
    e.add_argument("--json", metavar="FILE", type=output_file,
                   help="write the per-frame ground truth (fates) as JSON at exit")
    d.set_defaults(parser=d)


class _Interrupt:
    """First Ctrl-C: ask ``stop`` to finish cleanly; a second one raises KeyboardInterrupt."""

    def __init__(self, stop):
        self.stop = stop
        self.count = 0
        self.old = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, self._handler)
            if hasattr(signal, "SIGTERM"):
                self.old_term = signal.signal(signal.SIGTERM, self._handler)
        return self

    def _handler(self, signum, frame):
        self.count += 1
        if self.count > 1:
            raise KeyboardInterrupt
        self.stop()

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
            if hasattr(signal, "SIGTERM"):
                signal.signal(signal.SIGTERM, self.old_term)


def cmd_device(args) -> int:
    """Device tools: `fgfusion device emulate` runs an emulated iNEMO V2 board (docs/device.md)."""
    args.parser.print_help()
    return 2


def cmd_record(args) -> int:
    """Record an iNEMO V2 board: every sample is appended to FILE as it arrives (flushed every
    0.5 s), gaps are counted from the sample counter, a stall or an unplug is survived by reopening
    the port. Ctrl-C stops with the file complete. Load the result with --dataset inemo:FILE
    (docs/device.md)."""
    from .live import LiveRunner, make_estimator, rerun_sink
    from .recorder import Recorder

    mode = p.OutputMode(raw=args.mode == "raw", rate_hz=args.rate, mag=not args.no_mag)
    runner, close_sink = None, None
    if args.rerun and not args.live:
        raise ValueError("--rerun streams the live estimate: give --live METHOD too")
    if args.live:
        est = make_estimator(args.live, rate_hz=args.rate)
        sinks = []
        if args.rerun:
            sink, close_sink = rerun_sink(args.rerun)
            sinks.append(sink)
        runner = LiveRunner(est, sinks)
    progress = {"last": 0.0}

    def on_sample(s):
        if runner is not None:
            runner.on_sample(s)
        now = time.monotonic()
        if not args.quiet and now - progress["last"] >= 1.0:
            progress["last"] = now
            line = f"\rsession {s.session}  samples {rec.summary.samples}  gaps {rec.summary.gaps}" \
                   f" (missing {rec.summary.missing})"
            if runner is not None and runner.last is None and not runner.failed:
                line += "  live: characterising the initial rest, hold the board still"
            if runner is not None and runner.last is not None:
                from .. import rotations as rot
                e = rot.euler_zyx(runner.last.quat_wxyz[None])[0] * 57.29577951308232
                line += f"  roll {e[0]:6.1f} pitch {e[1]:6.1f} yaw {e[2]:6.1f} deg"
            print(line, end="", file=sys.stderr, flush=True)

    def on_event(kind, text):
        if not args.quiet and kind in ("stall", "unplug", "open", "nack", "no-reply", "discontinuity"):
            print(f"\n{kind}: {text}", file=sys.stderr, flush=True)

    if args.protocol == "line":
        from .recorder import LineRecorder
        if args.live:
            raise ValueError("--live is supported with --protocol inemo only (the line protocol's axes "
                             "are the device's own; load the log and run a method on it)")
        rec = LineRecorder(args.port, args.out, duration_s=args.duration,
                           stall_timeout_s=args.stall_timeout)
    else:
        rec = Recorder(args.port, args.out, mode=mode, duration_s=args.duration,
                       stall_timeout_s=args.stall_timeout, on_sample=on_sample, on_event=on_event)
    try:
        with _Interrupt(rec.stop):
            summary = rec.run()
    finally:
        if runner is not None:
            runner.finish()
        if close_sink is not None:
            close_sink()
    if not args.quiet:
        print(file=sys.stderr)
    d = summary.to_dict()
    d.pop("gap_list")
    print(f"recorded {summary.samples} samples to {args.out} in {summary.sessions} session(s); "
          f"{summary.gaps} gap(s), {summary.missing} sample(s) missing, {summary.duplicates} duplicate(s) "
          f"dropped, {summary.stalls} stall(s), {summary.unplugs} unplug(s)")
    if runner is not None:
        f = runner.figures()
        expected = summary.samples + summary.missing
        lag = f" (lag {f['lookahead_s']:g} s)" if f.get("lookahead_s") else ""
        print(f"live {runner.estimator.name}{lag}: {runner.estimates} estimates for {f['samples']} samples "
              f"({f['estimated_pct']:.1f} %); recorded {summary.samples} of {expected} "
              f"({100.0 * summary.samples / max(expected, 1):.1f} %); latency per sample p50 "
              f"{f['latency_ms_p50']:.3f} ms, p99 {f['latency_ms_p99']:.3f} ms"
              + (f"; solver update p50 {f['update_ms_p50']:.2f} ms, p99 {f['update_ms_p99']:.2f} ms"
                 if "update_ms_p50" in f else "")
              + (f" (failed: {runner.failed})" if runner.failed else ""))
    print(json.dumps(d, sort_keys=True))
    if summary.samples == 0:
        print("fgfusion: error: no samples recorded (is the board on that port?)", file=sys.stderr)
        return 1
    return 0


def cmd_emulate(args) -> int:
    """An emulated iNEMO V2 board on a pseudo-terminal: prints the port path, answers the protocol,
    streams the simulated thesis experiment, injects faults. Runs until Ctrl-C or --duration
    (board seconds)."""
    from .emulator import Faults, InemoEmulator, default_motion

    faults = Faults.parse(args.faults)
    emu = InemoEmulator(None, faults=faults, seed=args.seed, speed=args.speed)
    stop = threading.Event()
    with _Interrupt(stop.set):
        # the port first (a script waiting for it can start the recorder), then the motion
        emu.open()
        print(emu.port, flush=True)
        emu.imu = default_motion(args.seed, duration_s=args.motion_s)
        emu.start()
        print(f"emulated iNEMO V2 on {emu.port} (speed {args.speed:g}x); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        try:
            while not stop.wait(0.1):
                if args.duration is not None and emu.board_time_s >= args.duration:
                    break
        finally:
            emu.close()
    print(json.dumps({"board_time_s": round(emu.board_time_s, 3), "fates": emu.summary(),
                      "events": emu.events}), flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump([{"slot": s.slot, "session": s.session, "counter": s.counter,
                        "payload_hex": s.payload.hex(), "fate": s.fate} for s in emu.sent], f)
    return 0
