"""The docs run: every command in docs/cli.md and every python block of docs/*.md.

* ```console blocks: lines starting with ``$ `` are commands (the rest is sample output);
  ```sh blocks: every non-blank, non-comment line is a command. ``\\`` continues a line. A trailing
  ``# exit N`` comment gives the expected exit code (default 0). ```text blocks are not run.
* Commands run in order, each in its own ``bash -c`` (so quoting, ``$(...)`` and redirections
  work as in a terminal) where ``fgfusion`` is ``python -m fgfusion.cli`` of this checkout,
  headless (no DISPLAY, MPLBACKEND=Agg), in a scratch copy of the layout the docs assume: the
  current directory is a fresh directory next to a ``shared`` link to the real ``../shared`` (so
  ``../shared/data/...`` works as it does from the repository root), with a timeout each.
  A command ending in ``&`` runs in the background (its own process group, ended at the end
  of the module); when it redirects its output (``> FILE``) the next command waits until FILE
  has a first line, as a reader would wait for it.
* Every subcommand named in docs/cli.md must exist in the parser, and every subcommand of the
  parser must appear in docs/cli.md.
* ```python blocks of docs/*.md run in one namespace per page, in order.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
CLI_MD = DOCS / "cli.md"
SHARED = ROOT.parent / "shared"
TIMEOUT_S = 120

_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.S | re.M)


def cli_commands(text: str) -> list[tuple[str, int]]:
    """(command line, expected exit code) for every runnable command of a markdown page."""
    out: list[tuple[str, int]] = []
    for lang, body in _FENCE.findall(text):
        if lang not in ("console", "sh", "shell", "bash"):
            continue
        lines = body.splitlines()
        buf = ""
        for raw in lines:
            line = raw.rstrip()
            if lang == "console":
                if not buf and not line.startswith("$ "):
                    continue  # sample output
                if not buf:
                    line = line[2:]
            elif not buf and (not line.strip() or line.lstrip().startswith("#")):
                continue
            if line.endswith("\\"):
                buf += line[:-1] + " "
                continue
            cmd = (buf + line).strip()
            buf = ""
            code = 0
            m = re.search(r"#\s*exit\s+(\d+)\s*$", cmd)
            if m:
                code = int(m.group(1))
            out.append((cmd, code))
    return out


def _subcommands() -> set[str]:
    from fgfusion.cli import build_parser

    parser = build_parser()
    for a in parser._actions:  # argparse keeps the subparsers action here
        if a.__class__.__name__ == "_SubParsersAction":
            return set(a.choices)
    return set()


COMMANDS = cli_commands(CLI_MD.read_text()) if CLI_MD.exists() else []


def test_cli_md_covers_every_subcommand():
    if not CLI_MD.exists():
        pytest.skip("docs/cli.md not written yet")
    subs = _subcommands()
    named = set()
    for cmd, _ in COMMANDS:
        words = shlex.split(cmd, comments=True)
        assert words and words[0] == "fgfusion", f"docs/cli.md runs only fgfusion commands: {cmd!r}"
        sub = next((w for w in words[1:] if not w.startswith("-")), None)
        if sub is not None:
            assert sub in subs, f"docs/cli.md uses subcommand {sub!r}, which the CLI does not have"
            named.add(sub)
    missing = subs - named
    assert not missing, f"subcommands without an example in docs/cli.md: {sorted(missing)}"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    base = tmp_path_factory.mktemp("docs")
    if SHARED.exists():
        (base / "shared").symlink_to(SHARED)
    work = base / "work"
    work.mkdir()
    return work


_BACKGROUND: list[subprocess.Popen] = []


@pytest.fixture(scope="module", autouse=True)
def _end_background():
    yield
    for p in _BACKGROUND:  # only the process groups this module started
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
                p.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                os.killpg(p.pid, signal.SIGKILL)
    _BACKGROUND.clear()


def _bash(cmd: str) -> list[str]:
    prelude = f'fgfusion() {{ "{sys.executable}" -m fgfusion.cli "$@"; }}\n'
    return ["bash", "-c", prelude + cmd]


def _env() -> dict:
    env = dict(os.environ)
    for k in ("DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(k, None)
    env["MPLBACKEND"] = "Agg"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.parametrize("cmd,code", COMMANDS, ids=[c for c, _ in COMMANDS] or None)
def test_cli_md_command_runs(cmd, code, workdir):
    argv = shlex.split(cmd, comments=True)
    assert argv[0] == "fgfusion"
    if argv[-1] == "&" or cmd.split("#")[0].rstrip().endswith("&"):
        line = cmd.split("#")[0].rstrip()[:-1]
        log = open(workdir / f"background-{len(_BACKGROUND)}.log", "w")  # noqa: SIM115 - kept open
        _BACKGROUND.append(subprocess.Popen(_bash(line), cwd=workdir, env=_env(), stdout=log,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            start_new_session=True))
        m = re.search(r">\s*(\S+)", line)
        if m:
            target = workdir / m.group(1)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not (target.exists() and "\n" in target.read_text()):
                assert _BACKGROUND[-1].poll() is None, f"{cmd!r} ended early: {(workdir / log.name).read_text()}"
                time.sleep(0.1)
            assert target.exists() and target.read_text().strip(), f"{cmd!r} wrote nothing to {target}"
        return
    proc = subprocess.run(_bash(cmd), cwd=workdir, env=_env(), capture_output=True, text=True,
                          timeout=TIMEOUT_S, stdin=subprocess.DEVNULL)
    assert proc.returncode == code, (f"{cmd!r} exited {proc.returncode}, expected {code}\n"
                                     f"stdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-2000:]}")
    if code == 0:
        assert "Traceback" not in proc.stderr, proc.stderr[-2000:]


PAGES = sorted(p for p in DOCS.glob("*.md") if "```python" in p.read_text()) if DOCS.exists() else []


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES] or None)
def test_docs_python_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": f"docs_{page.stem}"}
    for i, (lang, body) in enumerate(_FENCE.findall(page.read_text())):
        if lang == "python":
            exec(compile(body, f"{page.name} block {i}", "exec"), ns)  # noqa: S102 - the docs' own examples


def test_parser_of_this_test():
    text = ("```console\n$ fgfusion methods\nsome output\n$ fgfusion view x.rrd  # exit 1\n```\n"
            "```sh\n# a comment\nfgfusion bench \\\n  --methods vqf\n```\n```text\nfgfusion nope\n```\n")
    assert cli_commands(text) == [("fgfusion methods", 0), ("fgfusion view x.rrd  # exit 1", 1),
                                  ("fgfusion bench    --methods vqf", 0)]


def test_methods_md_names_every_method_and_parameter():
    import dataclasses
    import inspect

    from fgfusion import estimators

    text = (DOCS / "methods.md").read_text()
    groups = re.split(r"^## ", text, flags=re.M)[1:]  # h2 sections
    for name, entry in estimators.METHODS.items():
        where = [g for g in groups if re.search(rf"^### `{re.escape(name)}`\s*$", g, re.M)]
        assert len(where) == 1, f"docs/methods.md: no (single) '### `{name}`' heading"
        try:
            func = entry.load()
        except ImportError as exc:  # a method whose module is not in this checkout yet
            pytest.fail(f"method {name}: {entry.target} does not load ({exc})")
        params = [p for p in inspect.signature(func).parameters.values() if p.name != "sequence"]
        names = [p.name for p in params if p.kind is not p.VAR_KEYWORD]
        if any(p.kind is p.VAR_KEYWORD for p in params) and entry.target.startswith("fgfusion.graph."):
            from fgfusion.graph.params import SmootherParams
            names += [f.name for f in dataclasses.fields(SmootherParams)]
        missing = [n for n in names if f"`{n}`" not in where[0]]
        assert not missing, f"docs/methods.md, method {name}: parameters not documented: {missing}"
