"""The recorder against the emulated iNEMO board with faults, 10 minutes of 50 Hz streaming.

Faster than real time (``--speed``, default 25: about 25 s of wall time). Faults: garbage bursts,
dropped, duplicated and cut frames, short stalls (gaps in a session), long stalls (the recorder
reopens the port), two unplugs. Prints the emulator's per-frame fates, what is on disk, and the
checks of :mod:`fgfusion.device.faultcheck`: every frame the host could verify is on disk exactly
once, nothing foreign, every injected drop inside a session reported as a gap, and the reported
gaps equal what is absent. Exit code 0 when every check holds.

    python benchmarks/bench_recorder_faults.py [--minutes 10] [--speed 25] [--seed 0] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time

from fgfusion.device.emulator import Faults, InemoEmulator
from fgfusion.device.faultcheck import check
from fgfusion.device.recorder import Recorder
from fgfusion.sim.thesis import simulate_thesis


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--speed", type=float, default=25.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", metavar="LOG", help="keep the recorder log here")
    ap.add_argument("--faults", metavar="SPEC", help="replace the per-frame fault rates, e.g. "
                    "garbage=30,drop=0.03,dup=0.02,truncate=0.01 (stalls and unplugs stay)")
    a = ap.parse_args(argv)
    dur = a.minutes * 60.0
    # faults spread over the run: short stalls (< the recorder's stall timeout in board time),
    # long ones (> it: reopen), unplugs; plus random per-frame faults
    f = Faults(garbage_per_min=4.0, drop=0.01, dup=0.005, truncate=0.002,
               stalls=[(dur * 0.10, 0.4), (dur * 0.25, 12.0), (dur * 0.45, 0.6), (dur * 0.70, 20.0)],
               disconnects=[(dur * 0.35, 5.0), (dur * 0.85, 3.0)])
    if a.faults:
        extra = Faults.parse(a.faults)
        f.garbage_per_min, f.garbage_max = extra.garbage_per_min, extra.garbage_max
        f.drop, f.dup, f.truncate = extra.drop, extra.dup, extra.truncate
    timeout_board_s = 5.0  # the recorder's stall timeout, in board seconds
    imu = simulate_thesis(a.seed, duration_s=dur + 30, rate_hz=50.0).imu
    out = a.keep or os.path.join(tempfile.mkdtemp(prefix="bench-rec-"), "faults.log")
    if os.path.exists(out):
        os.unlink(out)
    t0 = time.perf_counter()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    with InemoEmulator(imu, faults=f, seed=a.seed, speed=a.speed, first_counter=1) as emu:
        rec = Recorder(emu.port, out, stall_timeout_s=timeout_board_s / a.speed, cmd_timeout_s=0.3,
                       reopen_backoff_s=0.05)
        crashed = []

        def watch():
            while emu.board_time_s < dur:
                time.sleep(0.05)
            rec.stop()

        threading.Thread(target=watch, daemon=True).start()
        try:
            summary = rec.run()
        except Exception as exc:  # the figure we want to be zero
            crashed.append(repr(exc))
            raise
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    r = check(out, emu.sent)
    r.update({"wall_s": round(wall, 2), "board_s": round(emu.board_time_s, 1), "speed": a.speed,
              "cpu_s_process": round((cpu1.ru_utime + cpu1.ru_stime) - (cpu0.ru_utime + cpu0.ru_stime), 2),
              "recorder": {k: v for k, v in summary.to_dict().items() if k != "gap_list"},
              "crashed": crashed, "log": out, "log_bytes": os.path.getsize(out)})
    fates = r["fates"]
    print(f"board time {r['board_s']} s at 50 Hz, {a.speed:g}x real time: {r['wall_s']} s wall, "
          f"{r['cpu_s_process']} s CPU (emulator + recorder, one process)")
    print("emulator fates: " + ", ".join(f"{k} {v}" for k, v in sorted(fates.items())))
    print(f"on disk: {r['samples_on_disk']} samples ({r['log_bytes'] / 1e6:.1f} MB); host-verifiable "
          f"frames {r['must_be_on_disk']}, missing {r['missing_ok']}; written twice {r['written_twice']}; "
          f"foreign {r['foreign']}; faulted frames on disk {r['on_disk_but_faulted']}")
    print(f"unverifiable (followed by garbage or a cut frame): {r['unverifiable']}, of which kept "
          f"{r['unverifiable_kept']} (each checked exact)")
    print(f"gaps reported: {r['reported_gaps']} ({r['reported_missing']} samples); injected drops "
          f"{r['injected_drops']}; drops+stalled slots inside sessions {r['drops_in_sessions']}, "
          f"not reported {r['drops_not_reported']}; reported-vs-absent mismatch {r['gap_mismatch']}")
    s = summary
    print(f"recorder: sessions {s.sessions}, stalls {s.stalls}, unplugs {s.unplugs}, reopen attempts "
          f"{s.reopens}, duplicates dropped {s.duplicates}, parser resyncs {s.parser.get('resyncs')}, "
          f"bytes dropped {s.parser.get('dropped_bytes')}; crashed: {'yes' if crashed else 'no'}")
    if r["missing_ok_detail"]:
        print("missing:", r["missing_ok_detail"], "emulator events:", emu.events)
    print("ALL CHECKS HOLD" if r["ok"] else "CHECK FAILED")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(r, fh, indent=1, sort_keys=True, default=str)
    return 0 if r["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
