"""The data root is found one way (fgfusion.datapath), and no file names a path of one machine."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from fgfusion import datapath

ROOT = Path(__file__).resolve().parents[1]
# an absolute path into a home, a mount or a machine's work folder (POSIX or Windows)
ABSOLUTE = re.compile(r"(?:^|[^\w.~-])/(?:work|home|Users|root|mnt|media|scratch|data)/|\b[A-Za-z]:\\(?:Users|work)\\")
SKIP_SUFFIXES = {".png", ".jpg", ".rrd", ".hdf5", ".mat", ".npz", ".npy", ".pdf", ".gz", ".zip"}


def _tree_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                             cwd=ROOT, capture_output=True, text=True, check=True).stdout
        files = [ROOT / f for f in out.split("\0") if f]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an sdist): walk it
        skip = {".git", "__pycache__", ".venv", ".venv-ci", ".pytest_cache", ".ruff_cache"}
        files = [p for p in ROOT.rglob("*") if p.is_file() and not (skip & set(p.relative_to(ROOT).parts))]
    return [f for f in files if f.is_file() and f.suffix not in SKIP_SUFFIXES]


def test_no_absolute_machine_path_in_the_tree():
    files = _tree_files()
    assert len(files) > 50  # the walk found the repository
    hits = []
    for f in files:
        try:
            text = f.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if ABSOLUTE.search(line):
                hits.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()[:120]}")
    assert not hits, "absolute paths of one machine (use fgfusion.datapath / ../shared/data):\n" + "\n".join(hits)


def test_the_pattern_catches_what_it_must():
    sep, win = "/", "\\"  # the examples are assembled so that this file passes its own grep
    for bad in [f'DATA = Path("{sep}work/shared/data")', f"--dataset broad:{sep}home/ana/data/broad",
                f"C:{win}Users{win}ana{win}broad", f"'{sep}data/broad/01.mat'"]:
        assert ABSOLUTE.search(bad), bad
    for ok in ["../shared/data/broad", "broad:../shared/data/broad", "s3://bucket/data/x", "~/data/x",
               "fgfusion/io/data.py", "https://example.org/home/"]:
        assert not ABSOLUTE.search(ok), ok


def test_no_test_or_benchmark_resolves_the_data_itself():
    # one resolver: nobody else climbs to ../shared or reads FGFUSION_DATA
    # (conftest and the docs test build the ``../shared/data`` layout from datapath's answer)
    own = {Path(datapath.__file__).resolve(), Path(__file__).resolve(),
           ROOT / "tests" / "conftest.py", ROOT / "tests" / "test_docs_cli.py"}
    offenders = []
    for f in [*ROOT.glob("tests/*.py"), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("fgfusion/**/*.py")]:
        if f.resolve() in own:
            continue
        text = f.read_text()
        if re.search(r'"shared"|/shared/data|FGFUSION_DATA\b', text.split('"""', 2)[-1]):
            offenders.append(str(f.relative_to(ROOT)))
    assert not offenders, f"resolve the data root through fgfusion.datapath instead: {offenders}"


def test_no_test_skips_on_missing_data_by_itself():
    # a hand-made skip on a missing recording would pass CI silently: FGFUSION_REQUIRE_DATA only
    # turns the data/needs_data skips into failures
    offenders = [str(f.relative_to(ROOT)) for f in ROOT.glob("tests/test_*.py")
                 if f.name not in (Path(__file__).name, "test_docs_cli.py")  # (its skip is not about data)
                 and re.search(r"data_root|data_path\(|DATA\b", f.read_text())
                 and re.search(r"pytest\.skip\(|skipif\([^)]*(exists|is_file|is_dir)\(", f.read_text())]
    assert not offenders, f"use the data fixture or the needs_data marker (tests/conftest.py): {offenders}"


def _resolve_in_subprocess(env_extra: dict, cwd: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k not in (datapath.ENV_ROOT, datapath.ENV_REQUIRE)}
    env.update(env_extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", "from fgfusion import datapath; print(datapath.data_root())"],
                          cwd=cwd, env=env, capture_output=True, text=True, check=True).stdout.strip()


def test_default_root_is_beside_the_repository_whatever_the_cwd(tmp_path):
    expect = str(ROOT.parent / "shared" / "data")
    assert _resolve_in_subprocess({}, tmp_path) == expect
    assert _resolve_in_subprocess({}, ROOT / "docs") == expect


def test_env_overrides_and_relative_env_is_against_the_cwd(tmp_path):
    assert _resolve_in_subprocess({datapath.ENV_ROOT: str(tmp_path / "d")}, ROOT) == str(tmp_path / "d")
    assert _resolve_in_subprocess({datapath.ENV_ROOT: "rel/d"}, tmp_path) == str(tmp_path / "rel" / "d")


def _pytest_on(tmp_path, body: str, env_extra: dict) -> subprocess.CompletedProcess:
    test = tmp_path / "tests" / "test_probe.py"
    test.parent.mkdir()
    (test.parent / "conftest.py").write_text((ROOT / "tests" / "conftest.py").read_text())
    test.write_text(body)
    env = {k: v for k, v in os.environ.items() if k not in (datapath.ENV_ROOT, datapath.ENV_REQUIRE)}
    env.update(env_extra)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(test.parent)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


PROBE = '''
import pytest

pytestmark = pytest.mark.needs_data("broad/trials.json")

def test_a():
    pass

def test_b(data):
    data("euroc", "mav0")
'''


def test_missing_data_skips_with_the_path_as_reason(tmp_path):
    root = tmp_path / "nodata"
    root.mkdir()
    r = _pytest_on(tmp_path, PROBE, {datapath.ENV_ROOT: str(root)})
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 skipped" in r.stdout, r.stdout
    assert "skipped: 2 tests, by reason" in r.stdout
    assert f"data not found: {root / 'broad' / 'trials.json'}" in r.stdout


def test_missing_data_fails_when_required(tmp_path):
    root = tmp_path / "nodata"
    root.mkdir()
    r = _pytest_on(tmp_path, PROBE, {datapath.ENV_ROOT: str(root), datapath.ENV_REQUIRE: "1"})
    assert r.returncode != 0
    assert "2 failed" in r.stdout or "2 error" in r.stdout, r.stdout
    assert str(root / "broad" / "trials.json") in r.stdout


def test_missing_root_stops_the_required_session_naming_it(tmp_path):
    root = tmp_path / "moved-away"
    r = _pytest_on(tmp_path, PROBE, {datapath.ENV_ROOT: str(root), datapath.ENV_REQUIRE: "1"})
    assert r.returncode != 0
    assert f"the data folder {root} does not exist" in r.stdout + r.stderr


def test_present_data_runs(tmp_path):
    root = tmp_path / "d"
    (root / "broad").mkdir(parents=True)
    (root / "broad" / "trials.json").write_text("{}")
    (root / "euroc" / "mav0").mkdir(parents=True)
    r = _pytest_on(tmp_path, PROBE, {datapath.ENV_ROOT: str(root), datapath.ENV_REQUIRE: "1"})
    assert r.returncode == 0 and "2 passed" in r.stdout, r.stdout
    assert "skipped: 0 tests" in r.stdout


def test_require_raises_naming_the_path(tmp_path, monkeypatch):
    monkeypatch.setenv(datapath.ENV_ROOT, str(tmp_path))
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "broad"))):
        datapath.require("broad")
    (tmp_path / "broad").mkdir()
    assert datapath.require("broad") == tmp_path / "broad"
