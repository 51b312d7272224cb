"""The engine (fgfusion.parallel) and the results store: rows equal to the serial bench's, a dead
worker costs only its own runs, a store resumes; one 2-worker local Dask cluster (a few seconds)."""

from __future__ import annotations

import importlib.util
import json
import os

import pytest

from fgfusion import bench, estimators
from fgfusion.datapath import data_path
from fgfusion.fingerprints import jsonable
from fgfusion.parallel import Engine, run_runs
from fgfusion.registry import Entry
from fgfusion.store import ResultStore

DATA = data_path()
BROAD = DATA / "broad"
HAVE_DASK = importlib.util.find_spec("distributed") is not None
TIMING = {"runtime_s", "samples_per_s", "setup_s"}

needs_broad = pytest.mark.needs_data(BROAD / "trials.json")


def _crash(sequence, **_):
    """A method that kills its process (a segfault in compiled code, the OOM killer)."""
    os._exit(3)


def _fails(sequence, **_):
    raise ValueError("this method always fails")


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _jsonround(rows):
    return json.loads(json.dumps([jsonable(r) for r in rows]))


# ----------------------------------------------------------------------------------------------
# the store

def test_store_skips_a_torn_line_and_reruns_failed_rows(tmp_path, caplog):
    st = ResultStore(tmp_path / "s.jsonl")
    st.append([("a", {"sequence": "x", "total_rmse_deg": 1.5, "error": None}),
               ("b", {"sequence": "y", "total_rmse_deg": None, "error": "KilledWorker: ..."})])
    with open(st.path, "a") as f:
        f.write('{"key": "c", "row": {"seq')  # a run killed while writing
    again = ResultStore(st.path)
    assert set(again.rows) == {"a", "b"} and again.rows["a"]["total_rmse_deg"] == 1.5
    assert again.done("a") and not again.done("b") and not again.done("c")
    assert "line 3" in caplog.text


# ----------------------------------------------------------------------------------------------
# in process: the engine's rows are the serial bench's

@needs_broad
def test_in_process_engine_rows_equal_serial_bench(tmp_path):
    specs = [f"broad:{BROAD}:trials=07+28", "sim:thesis:seed=1"]
    methods = [("madgwick", {}), ("mahony", {"k_p": 0.5})]
    serial = bench.run_bench(bench.load_sequences(specs), methods, progress=False)
    st = ResultStore(tmp_path / "s.jsonl")
    with Engine() as eng:
        res = run_runs(specs, methods, engine=eng, store=st, progress=False)
    assert _strip(res.rows) == _strip(serial.rows)
    assert len(ResultStore(st.path)) == 6
    # resume: nothing runs again, the rows come back from the store equal (through JSON)
    with Engine() as eng:
        again = run_runs(specs, methods, engine=eng, store=ResultStore(st.path), resume=True, progress=False)
    assert again.meta["resumed_rows"] == 6 and again.meta["tasks"] == 0
    assert _strip(again.rows) == _strip(_jsonround(serial.rows))


def test_resume_needs_a_store_and_engine_checks_arguments():
    with pytest.raises(ValueError, match="store"):
        run_runs(["sim:thesis"], [("madgwick", {})], engine=Engine(), resume=True)
    with pytest.raises(ValueError, match="workers"):
        Engine(workers=0)
    with pytest.raises(ValueError, match="one"):
        Engine(workers=2, scheduler="tcp://x:1")


# ----------------------------------------------------------------------------------------------
# a 2-worker local cluster

@needs_broad
@pytest.mark.skipif(not HAVE_DASK, reason="dask.distributed not installed (the parallel extra)")
def test_two_worker_cluster_rows_equal_serial_and_a_killed_worker_loses_only_its_task(tmp_path):
    estimators.register(Entry("crash-test", f"{__name__}:_crash", "kills its worker"))
    estimators.register(Entry("fails-test", f"{__name__}:_fails", "raises"))
    try:
        specs = [f"broad:{BROAD}:trials=07"]  # one trial: one dead worker (a restart is seconds)
        methods = [("madgwick", {}), ("crash-test", {}), ("mahony", {}), ("fails-test", {})]
        good = [m for m in methods if not m[0].endswith("-test")]
        serial = bench.run_bench(bench.load_sequences(specs), good, progress=False)
        st = ResultStore(tmp_path / "s.jsonl")
        with Engine(workers=2, allowed_failures=0) as eng:
            assert eng.n_workers == 2
            res = run_runs(specs, methods, engine=eng, store=st, progress=False)
        assert [(r["sequence"], r["method"]) for r in res.rows] == \
            [("07_undisturbed_fast_rotation_B", m) for m, _ in methods]
        by_method = {m: [r for r in res.rows if r["method"] == m] for m, _ in methods}
        # the healthy runs: the serial rows to the last digit
        ok = [r for r in res.rows if r["method"] in ("madgwick", "mahony")]
        assert _strip(ok) == _strip(serial.rows)
        # the crashing task: an error row naming the dead worker; the raising one: the bench's error
        assert all(r["error"] and "KilledWorker" in r["error"] for r in by_method["crash-test"])
        assert all(r["total_rmse_deg"] is None for r in by_method["crash-test"])
        assert [r["error"] for r in by_method["fails-test"]] == ["ValueError: this method always fails"]
        # every row reached the store as it arrived; a resume reruns only the failed ones
        stored = ResultStore(st.path)
        assert len(stored) == 4 and sum(stored.done(k) for k in stored.rows) == 2
    finally:
        for name in ("crash-test", "fails-test"):
            estimators.METHODS.pop(name, None)
