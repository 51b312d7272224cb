"""The docs run: every command in docs/cli.md and every python block of docs/*.md.

* ```console blocks: lines starting with ``$ `` are commands (the rest is sample output);
  ```sh blocks: every non-blank, non-comment line is a command. ``\\`` continues a line. A trailing
  ``# exit N`` comment gives the expected exit code (default 0). ```text blocks are not run.
* Commands run in order in ONE headless subprocess (no DISPLAY, MPLBACKEND=Agg, a timeout),
  each through ``fgfusion.cli.main`` after bash has expanded its words (quoting and ``$(...)``
  work as in a terminal): one interpreter start instead of one per command keeps this matrix
  cheap on a shared machine. The current directory is a fresh scratch directory next to a
  ``shared/data`` link to the data root (``fgfusion.datapath``: ``$FGFUSION_DATA`` or the real
  ``../shared/data``), so ``../shared/data/...`` works as from the repository root; a command that
  reads it is skipped when the data is absent (failed under ``FGFUSION_REQUIRE_DATA=1``); later commands use the files earlier ones wrote. A command ending in ``&``
  runs in the background as a real ``bash`` process (its own process group, ended after the
  last command); when it redirects its output (``> FILE``) the next command waits until FILE has
  a first line, as a reader would. Foreground commands may not redirect or pipe.
* Every subcommand named in docs/cli.md must exist in the parser, and every subcommand of the
  parser must appear in docs/cli.md.
* ```python blocks of the docs/*.md pages that carry the marker ``<!-- docs-test: python blocks
  run -->`` run in one namespace per page, in order.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from fgfusion import datapath

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
CLI_MD = DOCS / "cli.md"
TIMEOUT_S = 600  # for the whole matrix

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


RUNNER = r"""
import contextlib, io, json, logging, os, re, signal, subprocess, sys, time, traceback
cmds = json.load(open(sys.argv[1]))
prelude = 'fgfusion() { "%s" -m fgfusion.cli "$@"; }\n' % sys.executable
from fgfusion.cli import main
results, background = [], []
for cmd, code in cmds:
    line = cmd.split("#")[0].rstrip()
    t0 = time.perf_counter()
    if line.endswith("&"):
        line = line[:-1].rstrip()
        log = open("background-%d.log" % len(background), "w")
        p = subprocess.Popen(["bash", "-c", prelude + line], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        background.append(p)
        m = re.search(r">\s*(\S+)", line)
        out = ""
        if m:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and p.poll() is None and not (
                    os.path.exists(m.group(1)) and "\n" in open(m.group(1)).read()):
                time.sleep(0.1)
            out = open(m.group(1)).read() if os.path.exists(m.group(1)) else ""
        ok = p.poll() is None and (not m or out.strip() != "")
        results.append(dict(cmd=cmd, rc=0 if ok else -1, out=out, err=open(log.name).read()[-2000:],
                            seconds=time.perf_counter() - t0))
        continue
    words = subprocess.run(["bash", "-c", 'printf "%s\\0" ' + line[len("fgfusion"):]], capture_output=True,
                           text=True).stdout.split("\0")[:-1]
    logging.root.handlers.clear()
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(words)
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException:
            rc = "exception"
            err.write(traceback.format_exc())
    results.append(dict(cmd=cmd, rc=rc, out=out.getvalue()[-3000:], err=err.getvalue()[-3000:],
                        seconds=time.perf_counter() - t0))
for p in background:  # the process groups started here, by their id
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGINT)
            p.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(p.pid, signal.SIGKILL)
json.dump(results, open(sys.argv[2], "w"))
"""


def _env() -> dict:
    env = dict(os.environ)
    for k in ("DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(k, None)
    env["MPLBACKEND"] = "Agg"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="module")
def cli_results(tmp_path_factory):
    base = tmp_path_factory.mktemp("docs")
    (base / "shared").mkdir()
    if datapath.data_root().is_dir():
        (base / "shared" / "data").symlink_to(datapath.data_root())
    work = base / "work"
    work.mkdir()
    for cmd, _ in COMMANDS:
        words = shlex.split(cmd.split("#")[0].rstrip().rstrip("&"))
        assert not ({">", ">>", "|", "<"} & set(words)) or cmd.split("#")[0].rstrip().endswith("&"), \
            f"docs/cli.md: a foreground command may not redirect or pipe: {cmd!r}"
    (base / "cmds.json").write_text(json.dumps(COMMANDS))
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(base / "cmds.json"), str(base / "results.json")],
                          cwd=work, env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, f"the docs runner failed:\n{proc.stderr[-3000:]}"
    return json.loads((base / "results.json").read_text())


@pytest.mark.parametrize("i", range(len(COMMANDS)), ids=[c for c, _ in COMMANDS] or None)
def test_cli_md_command_runs(i, data, cli_results):
    cmd, code = COMMANDS[i]
    if "../shared/data" in cmd:
        data()  # skips (or fails, when the data is required) with the data root named
    r = cli_results[i]
    assert r["cmd"] == cmd
    assert r["rc"] == code, (f"{cmd!r} exited {r['rc']}, expected {code}\n"
                             f"stdout:\n{r['out']}\nstderr:\n{r['err']}")
    if code == 0:
        assert "Traceback" not in r["err"], r["err"]


# pages opt in with this marker (other pages may show illustrative, incomplete snippets)
PY_MARKER = "<!-- docs-test: python blocks run -->"
PAGES = sorted(p for p in DOCS.glob("*.md") if PY_MARKER in p.read_text()) if DOCS.exists() else []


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
        assert not missing, (f"docs/methods.md, method {name}: parameters not documented: {missing} "
                             f"(add each, in backticks, to the section of '### `{name}`')")


def test_methods_md_presets_match_the_registry():
    from fgfusion import estimators

    text = (DOCS / "methods.md").read_text()
    for name, members in estimators.PRESETS.items():
        row = re.search(rf"^\| `{re.escape(name)}` \|(.*)\|\s*$", text, re.M)
        assert row, f"docs/methods.md: no preset row for {name!r}"
        listed = re.findall(r"`([^`]+)`", row.group(1))
        expanded = [m for x in listed for m in (estimators.PRESETS[x] if x in estimators.PRESETS else [x])]
        assert expanded == members, f"docs/methods.md preset {name}: {expanded} != registry {members}"
