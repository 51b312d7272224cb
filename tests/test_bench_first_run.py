"""benchmarks/bench_first_run.py's runs: the environment they see (the timings themselves are the
script's, never a test's)."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

from fgfusion import datapath

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_first_run.py"


def _script():
    spec = importlib.util.spec_from_file_location("bench_first_run", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_runs_write_and_read_bytecode_whatever_the_host_sets(tmp_path):
    """A host with PYTHONDONTWRITEBYTECODE=1 (this project's machine) made every run compile the
    package's source again (~15 % of a warm run's instructions): no run was bytecode-warm. The
    runs' interpreter must write bytecode; PYTHONPATH is dropped (the clone's install runs); the
    data root is kept when given and set when not."""
    child_env = _script().child_env
    root, mine = str(tmp_path / "data"), str(tmp_path / "mine")
    host = {"PATH": os.environ["PATH"], "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(tmp_path)}
    env = child_env(host, root)
    assert "PYTHONPATH" not in env and env[datapath.ENV_ROOT] == root
    assert host["PYTHONDONTWRITEBYTECODE"] == "1"  # the caller's mapping is left alone
    out = subprocess.run([sys.executable, "-c", "import sys; print(sys.dont_write_bytecode)"],
                         env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
    assert child_env({**host, datapath.ENV_ROOT: mine}, root)[datapath.ENV_ROOT] == mine
