"""The results store (fgfusion.store): a writer killed mid-row loses no complete row, and a resume
never serves a row computed from other parameters, defaults, data, scoring or code."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from fgfusion import estimators, store
from fgfusion.cli import main
from fgfusion.datapath import data_path
from fgfusion.parallel import Engine, run_runs
from fgfusion.registry import Entry
from fgfusion.store import ResultStore, row_key, run_identity

XIO = data_path() / "no_groundtruth_samples" / "xio_fusion" / "sensor_data.csv"
needs_xio = pytest.mark.needs_data(XIO)
SIM = "sim:thesis:duration_s=20"  # 1001 samples with truth: a run in well under a second
REPO = Path(__file__).resolve().parents[1]


def _lines(path: Path) -> list[dict]:
    """Every line of the store parsed (fails on a line that is not JSON)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _rows(path: Path) -> list[dict]:
    return [rec for rec in _lines(path) if "row" in rec]


# ----------------------------------------------------------------------------------------------
# a torn tail

_SLOW_WRITER = textwrap.dedent("""
    import pathlib, sys, time
    from fgfusion.store import ResultStore
    st = ResultStore(sys.argv[1])
    st.append([("a", {"sequence": "a", "total_rmse_deg": 1.0, "error": None}),
               ("b", {"sequence": "b", "total_rmse_deg": 2.0, "error": None})])
    real_open = pathlib.Path.open

    class Slow:  # writes byte by byte, flushed: a kill lands inside a row
        def __init__(self, f): self.f = f
        def __enter__(self): return self
        def __exit__(self, *a): self.f.close()
        def __getattr__(self, name): return getattr(self.f, name)
        def write(self, text):
            for ch in text:
                self.f.write(ch); self.f.flush(); time.sleep(0.002)

    pathlib.Path.open = lambda self, *a, **k: Slow(real_open(self, *a, **k))
    print("slow", flush=True)
    st.append([("c", {"sequence": "c", "total_rmse_deg": 3.0, "note": "x" * 2000, "error": None})])
""")


def test_append_after_a_writer_killed_mid_row_keeps_every_complete_row(tmp_path):
    path = tmp_path / "s.jsonl"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(path)], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout.readline().strip() == b"slow"
        complete = path.stat().st_size
        deadline = time.monotonic() + 30
        while path.stat().st_size < complete + 200:  # well inside row c (> 2000 bytes)
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert not path.read_bytes().endswith(b"\n")  # the kill left a torn row
    st = ResultStore(path)
    assert set(st.rows) == {"a", "b"}
    st.append([("d", {"sequence": "d", "total_rmse_deg": 4.0, "error": None})])
    st.append([("e", {"sequence": "e", "total_rmse_deg": 5.0, "error": None})])
    rows = _rows(path)  # every line parses
    assert [r["key"] for r in rows] == ["a", "b", "d", "e"]
    assert [r["row"]["total_rmse_deg"] for r in rows] == [1.0, 2.0, 4.0, 5.0]
    assert set(ResultStore(path).rows) == {"a", "b", "d", "e"}


def test_a_complete_last_record_without_its_newline_is_kept(tmp_path):
    path = tmp_path / "s.jsonl"
    path.write_text('{"key": "a", "row": {"error": null}}')
    st = ResultStore(path)
    st.append([("b", {"error": None})])
    assert [r["key"] for r in _rows(path)] == ["a", "b"]


@needs_xio
def test_bench_resume_after_a_torn_line_keeps_all_six_rows(tmp_path, capsys):
    """The issue's reproduction: 3 sequences, a torn last line, --resume with a second method."""
    specs = []
    for i in range(3):
        f = tmp_path / f"imu{i}.csv"
        shutil.copy(XIO, f)
        specs += ["--dataset", f"csv:{f}"]
    st = tmp_path / "s.jsonl"
    assert main(["bench", *specs, "--methods", "madgwick", "--store", str(st)]) == 0
    with st.open("a") as f:
        f.write('{"key": "torn", "row": {"sequ')
    assert main(["bench", *specs, "--methods", "madgwick,mahony", "--store", str(st), "--resume"]) == 0
    rows = _rows(st)
    assert len(rows) == 6 and len({r["key"] for r in rows}) == 6
    assert sorted((r["row"]["sequence"], r["row"]["method"]) for r in rows) == sorted(
        (f"imu{i}", m) for i in range(3) for m in ("madgwick", "mahony"))


# ----------------------------------------------------------------------------------------------
# the key

def _run(spec, methods, st, resume=False, euler=True):
    with Engine() as eng:
        return run_runs([spec], methods, engine=eng, store=st, resume=resume, euler=euler, progress=False)


def test_bench_resume_on_a_store_written_by_tune_reruns_without_nan_euler_angles(tmp_path):
    st = ResultStore(tmp_path / "s.jsonl")
    tuned = _run(SIM, [("madgwick", {})], st, euler=False)  # what tune writes
    assert tuned.rows[0]["roll_rmse_deg"] is None or tuned.rows[0]["roll_rmse_deg"] != tuned.rows[0]["roll_rmse_deg"]
    again = _run(SIM, [("madgwick", {})], ResultStore(st.path), resume=True, euler=True)
    assert again.meta["resumed_rows"] == 0
    r = again.rows[0]
    assert all(isinstance(r[k], float) and r[k] == r[k] for k in ("roll_rmse_deg", "pitch_rmse_deg", "yaw_rmse_deg"))
    # the same scoring resumes
    assert _run(SIM, [("madgwick", {})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 1


def _gain_one(sequence, *, gain: float = 1.0):
    return estimators.run("madgwick", sequence, beta=0.01 * gain)


def _gain_two(sequence, *, gain: float = 2.0):  # the same method after its default changed
    return estimators.run("madgwick", sequence, beta=0.01 * gain)


@needs_xio
def test_resume_keys_on_resolved_parameters(tmp_path, monkeypatch):
    monkeypatch.setitem(estimators.METHODS, "gain-test", Entry("gain-test", f"{__name__}:_gain_one", "test"))
    spec = f"csv:{XIO}"
    st = ResultStore(tmp_path / "s.jsonl")
    _run(spec, [("gain-test", {})], st)
    # the default typed out is the same run
    assert _run(spec, [("gain-test", {"gain": 1.0})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 1
    # a changed default is not
    monkeypatch.setitem(estimators.METHODS, "gain-test", Entry("gain-test", f"{__name__}:_gain_two", "test"))
    assert _run(spec, [("gain-test", {})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 0


@needs_xio
def test_resume_keys_on_the_data_content_not_its_path(tmp_path):
    f = tmp_path / "imu.csv"
    shutil.copy(XIO, f)
    st = ResultStore(tmp_path / "s.jsonl")
    _run(f"csv:{f}", [("madgwick", {})], st)
    assert _run(f"csv:{f}", [("madgwick", {})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 1
    lines = f.read_text().splitlines()
    cells = lines[5].split(",")
    cells[1] = str(float(cells[1]) + 1.0)  # one gyro sample changed, same path, same size class
    lines[5] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    assert _run(f"csv:{f}", [("madgwick", {})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 0


def test_row_key_changes_with_every_ingredient(tmp_path):
    calib, slam = tmp_path / "c.json", tmp_path / "s.txt"
    calib.write_text("{}")
    slam.write_text("0 0 0 0 0 0 0 1\n")
    base = dict(dataset="broad:x", sequence="07", data_sha256="d0", method="mahony", params={"k_p": 0.5},
                calibration=str(calib), slam=str(slam), euler=True)
    k = row_key(run_identity(**base))
    assert k == row_key(run_identity(**base))
    assert row_key(run_identity(**{**base, "params": {"k_p": 0.5, "k_i": 0.0012}})) == k  # k_i's default
    changed = [row_key(run_identity(**{**base, **change})) for change in (
        {"dataset": "broad:y"}, {"sequence": "08"}, {"data_sha256": "d1"}, {"method": "madgwick"},
        {"params": {"k_p": 0.52}}, {"euler": False}, {"calibration": None}, {"slam": None},
        {"code": "another-code"})]
    calib.write_text('{"gyro": 1}')  # same path, other content
    slam.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    changed += [row_key(run_identity(**base))]
    assert len(set(changed + [k])) == len(changed) + 1


def test_code_identity_names_source_and_numerical_dependencies(tmp_path):
    ident = store.code_identity()
    assert set(store.NUMERICAL_DEPENDENCIES) <= set(ident["dependencies"])
    import numpy
    import scipy
    assert ident["dependencies"]["numpy"] == numpy.__version__ and ident["dependencies"]["scipy"] == scipy.__version__
    assert ident["source_sha256"] == store.source_hash()
    # any edit of the packages' source changes the hash
    copy = tmp_path / "fgfusion"
    shutil.copytree(REPO / "fgfusion", copy, ignore=shutil.ignore_patterns("__pycache__"))
    before = store.source_hash([copy])
    (copy / "metrics.py").write_text((copy / "metrics.py").read_text() + "\n# edited\n")
    assert store.source_hash([copy]) != before
    other = {**ident, "dependencies": {**ident["dependencies"], "numpy": "0.0"}}
    assert store.code_digest(other) != store.code_digest(ident)


def test_every_stored_row_records_what_produced_it(tmp_path):
    st = ResultStore(tmp_path / "s.jsonl")
    _run(SIM, [("madgwick", {}), ("mahony", {"k_p": 0.5})], st)
    lines = _lines(st.path)
    assert "identity" in lines[0] and lines[0]["identity"] == store.code_identity()
    rows = [rec for rec in lines if "row" in rec]
    assert len(rows) == 2
    for rec in rows:
        run = rec["run"]
        assert rec["key"] == row_key(run)
        assert run["code"] == lines[0]["code"] and run["scoring"] == {"euler": True}
        assert run["dataset"] == SIM and run["sequence"] == rec["row"]["sequence"] and len(run["data_sha256"]) == 64
    assert rows[1]["run"]["params"]["k_p"] == 0.5 and rows[1]["run"]["params"]["k_i"] == 0.0012
    again = ResultStore(st.path)
    assert again.codes == {lines[0]["code"]: store.code_identity()} and len(again.runs) == 2


# ----------------------------------------------------------------------------------------------
# inputs the key missed (issue 34 item 1)

def _tum(path: Path, rate: float, seconds: float = 12.0, wobble: float = 0.4) -> None:
    """A TUM trajectory of a camera turning about the world's z and tilting a little."""
    from scipy.spatial.transform import Rotation

    t = np.arange(0.0, seconds, 1.0 / 30)
    r = Rotation.from_euler("zyx", np.column_stack([rate * t, wobble * np.sin(t), 0.2 * np.cos(0.7 * t)]))
    q = r.as_quat()  # x y z w
    lines = [f"{ti:.6f} 0 0 1.5 {x:.9f} {y:.9f} {z:.9f} {w:.9f}" for ti, (x, y, z, w) in zip(t, q)]
    path.write_text("\n".join(lines) + "\n")


def test_resume_sees_an_edited_file_named_inside_the_spec_options(tmp_path):
    """``slamfile:SLAM:truth=GT``: the truth file is named inside the options. Edited in place, the
    sequence is loaded again and its rows run again (before: the process's sequence cache stamped
    only the spec's path parts, so the old sequence and its stored row were served)."""
    slam, gt = tmp_path / "slam.txt", tmp_path / "gt.txt"
    _tum(slam, 0.3)
    _tum(gt, 0.3)
    spec = f"slamfile:{slam}:truth={gt},prepend_rest_s=2"
    st = ResultStore(tmp_path / "s.jsonl")
    first = _run(spec, [("madgwick", {})], st)
    assert _run(spec, [("madgwick", {})], ResultStore(st.path), resume=True).meta["resumed_rows"] == 1
    _tum(gt, 0.5, wobble=0.1)  # another truth, same path
    again = _run(spec, [("madgwick", {})], ResultStore(st.path), resume=True)
    assert again.meta["resumed_rows"] == 0
    assert again.rows[0]["total_rmse_deg"] != first.rows[0]["total_rmse_deg"]
    runs = list(ResultStore(st.path).runs.values())
    assert len({r["data_sha256"] for r in runs}) == 2


def test_a_row_is_keyed_on_the_data_where_it_was_read(tmp_path, monkeypatch):
    """The data hash of a row is the one of the sequence its task loaded, not the one of the
    listing (on a cluster another machine: before, a worker reading other data filed its rows under
    the listing's hash)."""
    from fgfusion import parallel

    listed = Engine.list_sequences

    def list_then_change_the_data(self, dataset, slam):
        out = listed(self, dataset, slam)
        # the tasks load the data again, and find other content (as a worker on another machine)
        monkeypatch.setattr(parallel, "sequence_digest", lambda seq: "f" * 64)
        parallel._loaded_at.cache_clear()
        return out

    monkeypatch.setattr(Engine, "list_sequences", list_then_change_the_data)
    st = ResultStore(tmp_path / "s.jsonl")
    res = _run(SIM, [("madgwick", {})], st)
    assert res.rows[0]["error"] is None
    (key, run), = ResultStore(st.path).runs.items()
    assert run["data_sha256"] == "f" * 64 and key == row_key(run)


def _pretend_other_code() -> None:
    """Run on a worker: from now on it reports another code digest (as a worker with other code)."""
    import fgfusion.parallel
    import fgfusion.store

    other = lambda identity=None: "0" * 24  # noqa: E731
    fgfusion.store.code_digest = other
    fgfusion.parallel.code_digest = other


needs_dask = pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="needs dask.distributed")


@needs_dask
def test_a_worker_running_other_code_gives_no_row_under_the_clients_code(tmp_path, monkeypatch):
    """The code digest is checked where each task runs: workers whose code changed after the run's
    start (or joined with other code) give error rows, which the store never serves (before: the
    run checked one task on one worker at the start, and filed the others' rows under its digest)."""
    listed = Engine.list_sequences

    def list_then_change_the_workers(self, dataset, slam):
        out = listed(self, dataset, slam)
        self.client.run(_pretend_other_code)
        return out

    monkeypatch.setattr(Engine, "list_sequences", list_then_change_the_workers)
    st = ResultStore(tmp_path / "s.jsonl")
    with Engine(workers=2) as eng:
        res = run_runs([SIM], [("madgwick", {}), ("mahony", {})], engine=eng, store=st, progress=False)
    assert all(r["error"] and "other fgfusion code" in r["error"] for r in res.rows), [r["error"] for r in res.rows]
    again = ResultStore(st.path)
    assert len(again.rows) == 2 and not any(again.done(k) for k in again.rows)


@needs_dask
def test_the_run_stops_at_once_when_any_worker_runs_other_code(tmp_path, monkeypatch):
    """Before the run every worker is asked for its code digest (before: one task on one worker)."""
    with Engine(workers=2) as eng:
        worker = sorted(eng.client.scheduler_info()["workers"])[1]
        eng.client.run(_pretend_other_code, workers=[worker])
        with pytest.raises(RuntimeError, match="other fgfusion code") as exc:
            run_runs([SIM], [("madgwick", {})], engine=eng, progress=False)
    assert worker in str(exc.value)


def test_a_run_without_resume_parses_none_of_the_rows_before_it(tmp_path, monkeypatch):
    """Without --resume the store is appended to only: opening it read (json-parsed) and held every
    row of every earlier run (~9 kB and ~27 µs a bench row), work that grew with the runs before
    (failed before: 0, 1, 2 runs' rows parsed). Its code identity is still read (written once), and
    --resume still reads and serves the rows."""
    parsed = []

    class CountingJson:  # the store module's json, counting the row lines it parses
        dumps = staticmethod(json.dumps)
        JSONDecodeError = json.JSONDecodeError

        @staticmethod
        def loads(text):
            rec = json.loads(text)
            parsed.append("row" in rec)
            return rec

    monkeypatch.setattr(store, "json", CountingJson)
    st = tmp_path / "s.jsonl"
    rows_parsed = []
    for _ in range(3):
        parsed.clear()
        assert main(["bench", "--dataset", SIM, "--methods", "vqf", "--store", str(st)]) == 0
        rows_parsed.append(sum(parsed))
    assert rows_parsed == [0, 0, 0]
    recs = _lines(st)
    assert sum("code" in r and "row" not in r for r in recs) == 1 and len(_rows(st)) == 3
    parsed.clear()
    assert main(["bench", "--dataset", SIM, "--methods", "vqf", "--store", str(st), "--resume"]) == 0
    assert sum(parsed) == 3 and len(_rows(st)) == 3  # read, the row served, nothing appended
