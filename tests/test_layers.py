"""The layer contract ([tool.importlinter] in pyproject.toml, docs/architecture.md) holds, and it
can fail: an import back up (one inside a function too) in a copy of the packages breaks it."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(cwd), "PATH": str(Path(sys.executable).parent), "HOME": str(cwd),
           "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run([LINT, "--config", str(cwd / "pyproject.toml"), "--no-cache"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def lint_available():
    if not Path(LINT).exists():
        pytest.fail("lint-imports not installed: pip install -e '.[dev]' (import-linter)")


def test_the_layer_contract_is_kept(lint_available):
    out = _lint(ROOT)
    print(out.stdout)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


def test_an_import_back_up_breaks_it(lint_available, tmp_path):
    for pkg in ("fgfusion", "kalman_baseline"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "templates"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    metrics = tmp_path / "fgfusion" / "metrics.py"
    # inside a function, as the circles this contract replaced were
    metrics.write_text(metrics.read_text() + "\n\ndef _up():\n    from .graph import smoother  # noqa\n")
    out = _lint(tmp_path)
    assert out.returncode != 0, out.stdout
    assert "fgfusion.metrics -> fgfusion.graph.smoother" in out.stdout, out.stdout


def test_no_import_circle_anywhere():
    """Every import counted, those inside functions too (.ci/import_graph.py): the contract above allows
    a circle inside one layer (graph.batch <-> graph.iron, device.live <-> device.live_graph landed that
    way, and only CI's separate step saw them); this test is the same check inside the test command."""
    out = subprocess.run([sys.executable, str(ROOT / ".ci" / "import_graph.py")], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert " 0 circles" in out.stdout, out.stdout
