"""CLI smoke: ``fgfusion device emulate`` and ``fgfusion record --live … --rerun …`` (headless)."""

from __future__ import annotations

import json

import numpy as np

from fgfusion.cli import main
from fgfusion.device.emulator import InemoEmulator
from fgfusion.sim.thesis import simulate_thesis


def test_emulate_prints_the_port_and_the_fates(capsys, tmp_path):
    gt = tmp_path / "gt.json"
    rc = main(["device", "emulate", "--duration", "2", "--speed", "20", "--motion-s", "20",
               "--faults", "drop=0.1", "--json", str(gt)])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    assert out[0].endswith("ttyINEMO0")
    summary = json.loads(out[-1])
    assert summary["board_time_s"] >= 2 and summary["fates"] == {}  # nobody sent Start
    assert json.loads(gt.read_text()) == []


def test_record_live_to_rerun(capsys, tmp_path):
    from fgfusion.viz.rerun_bridge import summarize
    log, rrd = tmp_path / "r.log", tmp_path / "r.rrd"
    seq = simulate_thesis(0, duration_s=30.0, rate_hz=50.0)
    with InemoEmulator(seq.imu, speed=10) as emu:
        # a generous duration: on a loaded CI machine the handshake alone can take a second
        rc = main(["record", "--port", emu.port, "--out", str(log), "--duration", "4", "--quiet",
                   "--live", "ahrs-ekf:rest_s=0,noise=thesis", "--rerun", str(rrd)])
    out = capsys.readouterr().out
    assert rc == 0, out
    n = int(out.split("recorded ")[1].split()[0])
    assert n > 150
    assert f"live ahrs-ekf: {n} estimates" in out
    ents = {e["entity"]: e for e in summarize(str(rrd))}
    body = [e for k, e in ents.items() if k.endswith("ahrs-ekf/body")]
    assert body and body[0]["rows"] == n
    assert np.isfinite(json.loads(out.strip().splitlines()[-1])["samples"])


def test_record_rejects_rerun_without_live(capsys, tmp_path):
    rc = main(["record", "--port", "/nonexistent", "--out", str(tmp_path / "x.log"), "--rerun", "x.rrd"])
    assert rc == 2
    assert "--live" in capsys.readouterr().err
