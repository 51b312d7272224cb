"""`fgfusion view` and `fgfusion plots` through the real command line (headless)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("rerun")
pytest.importorskip("matplotlib")

from conftest import tiny_recording  # noqa: E402

from fgfusion.cli import main  # noqa: E402


@pytest.fixture()
def rrd(tmp_path):
    return tiny_recording(tmp_path / "tiny.rrd", "ahrs-ekf", step=2)


def test_view_without_display_says_how(rrd, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert main(["view", str(rrd)]) == 1
    err = capsys.readouterr().err
    assert "no display" in err and f"rerun {rrd.name}" in err and "--summary" in err


def test_view_with_display_spawns_viewer(rrd, monkeypatch, capsys):
    calls = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr("subprocess.Popen", lambda cmd, **kw: calls.append(cmd))
    assert main(["view", str(rrd)]) == 0
    assert len(calls) == 1 and calls[0][-1] == str(rrd)


def test_view_summary_counts(rrd, capsys):
    assert main(["view", str(rrd), "--summary"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln.split() for ln in out.splitlines()[1:]}
    assert lines["/world/ahrs-ekf/body"][1] == "20"
    assert lines["/world/truth/body"][1] == "40"
    assert lines["/plots/euler/roll/truth"][2] == "0.000..1.950"


def test_view_bad_files(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.rrd")]) == 2
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    assert main(["view", str(bad)]) == 2
    assert "not a readable rerun recording" in capsys.readouterr().err


def test_plots_from_bench_json(tmp_path, capsys):
    rows = [{"sequence": f"s{i}", "method": m, "params": {}, "groups": ["slow"] if i else ["fast"],
             "total_rmse_deg": 1.0 + i + (m == "vqf"), "heading_rmse_deg": 2.0, "error": None}
            for i in range(3) for m in ("vqf", "madgwick")]
    js = tmp_path / "bench.json"
    js.write_text(json.dumps({"rows": rows, "meta": {}}))
    out = tmp_path / "plots"
    assert main(["plots", str(js), "--out", str(out), "--metric", "total_rmse_deg",
                 "--metric", "heading_rmse_deg", "--formats", "png"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["group_bars_heading_rmse_deg.png",
                                                     "group_bars_total_rmse_deg.png"]
    js.write_text("{nope")
    assert main(["plots", str(js), "--out", str(out)]) == 2
