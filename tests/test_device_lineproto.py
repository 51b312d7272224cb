"""The plain line protocol (units, garbage, restarts) and the log loader's edge cases."""

from __future__ import annotations

import math
import os
import random
import threading
import time
import tty

import numpy as np
import pytest

from fgfusion import datasets
from fgfusion.device.lineproto import LineParser, format_header, format_line
from fgfusion.device.recorder import LineRecorder


def test_units_from_bracket_header_and_units_line():
    par = LineParser()
    out = par.feed(b"t[ms],gx[deg/s],gy[deg/s],gz[deg/s],ax[g],ay[g],az[g],mx[mG],my[mG],mz[mG]\n"
                   b"1000,180,0,-90,0,0,-1,450,0,-300\n1020,0,0,0,0,0,-1,0,0,0\n")
    assert len(out) == 2  # (the first line of a stream is confirmed by the second)
    s = out[0]
    assert s.t == 1.0
    np.testing.assert_allclose(s.gyr, [math.pi, 0, -math.pi / 2])
    np.testing.assert_allclose(s.acc, [0, 0, -9.80665])
    np.testing.assert_allclose(s.mag, [45.0, 0, -30.0])
    out = par.feed(b"# units: t=s gyr=rad/s acc=m/s2 mag=uT\n1.5,0.1,0.2,0.3,1,2,3\n")
    assert out[0].t == 1.5 and out[0].mag is None
    np.testing.assert_allclose(out[0].acc, [1, 2, 3])


def test_garbage_partial_lines_duplicates_and_restarts():
    par = LineParser()
    par.set_units(t="s", gyr="rad/s", acc="m/s2", mag="uT")
    data = (b"\x00\xff garbage\n1,2,3\n" + b"0.0,0,0,0,0,0,9.8,1,2,3\n0.0,0,0,0,0,0,9.8,1,2,3\n"
            b"0.01,0,0,0,0,0,9.8,1,2,nan\n0.02,0,0,0,0,0,9.8,1,2,3\r\n0.001,0,0,0,0,0,9.8,1,2,3\n"
            b"0.011,0,0,0,0,0,9.8,1,2,3\n" b"-" b"0.031,0,0,0,0,0,9.8,1,2,3\n0.041,0,0,0,0,0,9.8,1,2,3\n0.0")
    out = []
    for i in range(0, len(data), 7):  # chunked
        out.extend(par.feed(data[i:i + 7]))
    # a restart (0.02 -> 0.001) is accepted once the next line continues it; the line with garbage
    # glued to its front ("-0.031") does not continue anything and is discarded
    assert [s.t for s in out] == [0.0, 0.02, 0.001, 0.011, 0.041]
    assert [s.session for s in out] == [1, 1, 2, 2, 2]
    assert par.stats.duplicates == 1 and par.stats.rejected >= 3


def test_line_parser_fuzz_never_raises_and_yields_only_sent_lines():
    rng = random.Random(3)
    par = LineParser()
    par.set_units(t="s", gyr="rad/s", acc="m/s2", mag="uT")
    sent, recoverable, prev_ends_line, got = {}, 0, True, []
    for k in range(3000):
        if rng.random() < 0.5:
            t = (k + 1) * 0.01
            g = [rng.gauss(0, 1) for _ in range(3)]
            sent[t] = g
            recoverable += prev_ends_line
            line = format_line(t, g, [rng.gauss(0, 1) for _ in range(3)], [1, 2, 3]).encode() + b"\n"
        else:
            line = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        prev_ends_line = line.endswith(b"\n")
        got.extend(par.feed(line))
    for smp in got:
        assert smp.t in sent and np.array_equal(smp.gyr, sent[smp.t])
    assert recoverable - 2 <= len(got) <= recoverable


def test_line_recorder_over_a_pty_and_loader(tmp_path):
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    path = str(tmp_path / "line.log")
    rec = LineRecorder(port, path, stall_timeout_s=5.0)
    th = threading.Thread(target=rec.run, daemon=True)
    th.start()
    time.sleep(0.3)
    lines = [format_header()]
    t = np.arange(200) * 0.02
    for k in range(200):
        lines.append(format_line(t[k], [0.1, -0.2, 0.3], [0.0, 0.0, -9.8], [20.0, 0.0, 40.0]))
    os.write(master, ("\n".join(lines) + "\n").encode())
    time.sleep(0.5)
    rec.stop()
    th.join(5)
    os.close(master)
    os.close(slave)
    seq = datasets.load(f"inemo:{path}")[0]
    assert len(seq.imu) == 200
    np.testing.assert_allclose(seq.imu.t, t - t[0], atol=1e-9)
    np.testing.assert_allclose(seq.imu.gyr[0], [0.1, -0.2, 0.3])
    assert seq.meta["protocol"] == "line"


def test_inemo_log_loader_errors_and_cut_last_line(tmp_path):
    p = tmp_path / "x.log"
    p.write_text("not a log\n")
    with pytest.raises(ValueError, match="not an fgfusion iNEMO log"):
        datasets.load(f"inemo:{p}")
    with pytest.raises(ValueError, match="body"):
        datasets.load(f"inemo:{p}:body=enu")
    info = ('{"mode": {"acc": true, "ahrs": false, "gyro": true, "mag": true, "n_samples": 0, '
            '"pressure": false, "rate_hz": 50, "raw": false, "temperature": false}, "note": "", "scale": '
            '{"acc_m_s2_per_unit": [0.00980665, 0.00980665, 0.00980665], "gyr_rad_s_per_unit": '
            '[0.017453292519943295, 0.017453292519943295, 0.017453292519943295], "mag_uT_per_unit": [0.1, 0.1, 0.1]}}')
    text = ("#fgfusion-inemo-log 1\n#meta {}\nS,1,100.0," + info + "\n"
            "D,1,1,1,100.02,0,0,-1000,90,0,0,450,0,0,,\n"
            "D,1,2,2,100.04,0,0,-1000,90,0,0,450,0,0,,\n"
            "G,1,3,2,100.1\n"
            "D,1,5,5,100.1,0,0,-1000,90,0,0,450,0,0,,\n"
            "D,1,6,6,100.12,0,0,-10")  # cut by a crash
    p.write_text(text)
    seq = datasets.load(f"inemo:{p}:body=frd")[0]
    assert len(seq.imu) == 3 and seq.meta["skipped_lines"] == 1
    np.testing.assert_allclose(seq.imu.t, [0, 0.02, 0.08])  # counter time, across the gap
    # sensor (90 °/s about x, 1 g on -z, 45 µT on x) -> FRD (y, x, -z)
    np.testing.assert_allclose(seq.imu.gyr[0], [0, math.pi / 2, 0])
    np.testing.assert_allclose(seq.imu.acc[0], [0, 0, 9.80665])
    np.testing.assert_allclose(seq.imu.mag[0], [0, 45.0, 0])
    assert seq.meta["gaps"] == [(1, 3, 2, 100.1)]
