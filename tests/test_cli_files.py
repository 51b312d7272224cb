"""Every file the command line writes goes where the user said (--out, --json, --store, --report,
--plots, --rerun) or into the documented caches of the libraries used (issue 27 item 5): the
commands run in an empty folder with HOME and TMPDIR pointed at other empty ones; then all three
are listed, and the repository's own tree is checked to be unchanged (numba's kernel cache and the
thesis filters' C kernels built at first use included, issues 34 item 4 and 32 item 4)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SIM = "sim:thesis:duration_s=20"
# the caches the libraries keep under HOME, as docs/cli.md lists them: matplotlib's font cache
# and config, and what fgfusion compiles (the C kernels of an uninstalled tree; numba's cache,
# $NUMBA_CACHE_DIR when set). Everything else under HOME fails the test.
DOCUMENTED_HOME = (".cache/matplotlib/", ".config/matplotlib/", ".cache/fgfusion/numba/",
                   ".cache/fgfusion/kernels/")
# what may stay in TMPDIR after the commands (docs/cli.md): nothing of ours; Dask's scratch space
DOCUMENTED_TMP = ("dask-scratch-space/",)


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime) of every file of the repository's packages (Python's bytecode aside)."""
    out = {}
    for pkg in ("fgfusion", "kalman_baseline"):
        for p in (root / pkg).rglob("*"):
            if p.is_file() and p.suffix != ".pyc":
                st = p.stat()
                out[p.relative_to(root).as_posix()] = (st.st_size, st.st_mtime_ns)
    return out


def test_cli_writes_only_where_told(tmp_path):
    pytest.importorskip("rerun")
    pytest.importorskip("matplotlib")
    pytest.importorskip("jinja2")
    pytest.importorskip("plotly")
    work, home = tmp_path / "work", tmp_path / "home"
    work.mkdir()  # out/ is made by the first command writing into it (--json, --out, --report, ...)
    home.mkdir()
    # NUMBA_CACHE_DIR as the caller has it (unset: numba's default, which put the cache into the
    # repository's tree; set: where the user told it)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XDG_", "MPLCONFIGDIR", "DASK_"))}
    env.update(HOME=str(home), PYTHONPATH=str(REPO), MPLBACKEND="Agg", TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    cmds = [
        ["methods"], ["datasets"],
        ["bench", "--dataset", SIM, "--methods", "madgwick,mahony,ahrs-ekf", "--json", "out/b.json", "--report", "out/rep",
         "--plots", "out/plots", "--rerun", "out/run.rrd"],
        ["run", "--dataset", SIM, "--method", "madgwick", "--out", "out/est.tum"],
        ["tune", "madgwick", "--dataset", SIM, "--grid", "beta=0.05:0.15:0.05", "--json", "out/tune.json",
         "--store", "out/tune.jsonl"],
        ["report", "out/b.json", "out/tune.json", "out/tune.jsonl", "-o", "out/rep2"],
        ["view", "out/run.rrd", "--summary"],
        ["plots", "out/b.json", "--out", "out/figs"],
        ["calibrate", "sim:rest:duration_s=20", "--out", "out/calib.json"],
    ]
    if importlib.util.find_spec("distributed") is not None:
        cmds.append(["bench", "--dataset", SIM, "--methods", "madgwick", "--workers", "2", "--store", "out/s.jsonl"])
    tree = _tree(REPO)
    for argv in cmds:
        out = subprocess.run([sys.executable, "-m", "fgfusion.cli", *argv], cwd=work, env=env, capture_output=True,
                             text=True, timeout=600)
        assert out.returncode == 0, (argv, out.stderr[-1500:])
    written = _files(work)
    stray = sorted(f for f in written if not f.startswith("out/"))
    assert not stray, stray
    for named in ("out/b.json", "out/rep/index.html", "out/rep/report-data.json", "out/run.rrd", "out/est.tum",
                  "out/tune.json", "out/tune.jsonl", "out/rep2/index.html", "out/calib.json"):
        assert named in written, named
    assert any(f.startswith("out/plots/") for f in written) and any(f.startswith("out/figs/") for f in written)
    changed = sorted(f for f, st in _tree(REPO).items() if tree.get(f) != st)
    assert not changed, f"written into the repository's tree: {changed}"
    in_home = sorted(f for f in _files(home) if not f.startswith(DOCUMENTED_HOME))
    assert not in_home, in_home
    in_tmp = sorted(f for f in _files(tmp_path / "tmp") if not f.startswith(DOCUMENTED_TMP))
    assert not in_tmp, in_tmp
    print(f"work: {len(written)} files under out/; home: {sorted(_files(home))}; "
          f"tmp: {sorted(_files(tmp_path / 'tmp'))}")
