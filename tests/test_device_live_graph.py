"""``fgfusion record --live fg-isam2 | fg-fixed-lag --rate 400`` keeps up with the emulated board
(issue 30 item 6): nearly every sample recorded, an estimate for nearly every one, the latency
printed, and the estimate close to the simulated truth."""

from __future__ import annotations

import re

import numpy as np
import pytest

from fgfusion import rotations as rot
from fgfusion.cli import main
from fgfusion.device import live
from fgfusion.device.emulator import InemoEmulator
from fgfusion.sim.thesis import simulate_thesis


@pytest.fixture(scope="module")
def sim400():
    return simulate_thesis(1, duration_s=20.0, rate_hz=400.0, rest_s=3.0)


@pytest.mark.parametrize("method", ["fg-isam2", "fg-fixed-lag"])
def test_record_live_graph_at_400_hz_keeps_up_with_the_board(capsys, tmp_path, sim400, method):
    log, rrd = tmp_path / "r.log", tmp_path / "live.rrd"
    with InemoEmulator(sim400.imu, speed=2) as emu:  # ~8 s of board time
        rc = main(["record", "--port", emu.port, "--out", str(log), "--duration", "4", "--quiet", "--rate", "400",
                   "--live", f"{method}:rest_s=1.5,declination_deg=4.5", "--rerun", str(rrd)])
    out = capsys.readouterr().out
    assert rc == 0, out
    line = next(s for s in out.splitlines() if s.startswith(f"live {method}"))
    if method == "fg-fixed-lag":
        assert "(lag " in line  # its look-ahead named
    est_pct = float(re.search(r"\(([\d.]+) %\); recorded", line).group(1))
    rec_pct = float(re.search(r"recorded \d+ of \d+ \(([\d.]+) %\)", line).group(1))
    p50, p99 = map(float, re.search(r"p50 ([\d.]+) ms, p99 ([\d.]+) ms", line).groups())
    n = int(re.search(r"for (\d+) samples", line).group(1))
    assert n > 1500  # 400 Hz for seconds
    assert rec_pct >= 97.0 and est_pct >= 90.0, line
    assert 0 < p50 <= p99


def test_live_graph_tracks_the_truth_and_emits_each_sample_once(sim400):
    imu = sim400.imu
    for spec in ("fg-isam2:rest_s=3,declination_deg=4.5", "fg-fixed-lag:rest_s=3,declination_deg=4.5"):
        est = live.make_estimator(spec, rate_hz=400)
        out = []
        for k in range(len(imu)):
            out.extend(est.push(live.LiveSample(float(imu.t[k]), imu.gyr[k], imu.acc[k], imu.mag[k])))
        out.extend(est.finish())
        t = np.array([e.t for e in out])
        assert np.array_equal(t, imu.t), spec  # every sample once, in order
        q = np.array([e.quat_wxyz for e in out])
        err = np.degrees(rot.angle_between(q, sim400.truth.quat_wxyz))
        # a wrong frame, unit or sign is tens of degrees; the offline fg-isam2 gets 0.16° here
        assert np.median(err) < 2.5 and err.max() < 5.0, (spec, np.median(err), err.max())
        assert est.update_ms and np.median(est.update_ms) < 50.0
