"""Nothing served beyond this machine unless asked, nothing sent anywhere (issue 27 items 1, 2):
`fgfusion view --web` listens on loopback only, the rerun viewers fgfusion starts run with rerun's
analytics off, and the main job opens no socket to anything but loopback."""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import tiny_recording

from fgfusion.cli import main
from fgfusion.viz import _common
from fgfusion.viz.cli import _viewer_command, is_loopback

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def rrd(tmp_path):
    pytest.importorskip("rerun")
    return tiny_recording(tmp_path / "tiny.rrd", "madgwick")


def _listening(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket listening in process ``pid`` and its children."""
    psutil = pytest.importorskip("psutil")
    out = set()
    try:
        procs = [psutil.Process(pid)] + psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return out
    for p in procs:
        try:
            conns = p.net_connections(kind="tcp")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        out |= {(c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN}
    return out


def _serve(rrd, *extra, wait_ports):
    """Start `fgfusion view --web` in a process; return it once ``wait_ports`` listen (or fail)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "BROWSER": "true"}  # rerun opens no browser
    proc = subprocess.Popen([sys.executable, "-m", "fgfusion.cli", "view", str(rrd), "--web", *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 60
    while True:
        seen = _listening(proc.pid)
        if set(wait_ports) <= {p for _, p in seen}:
            return proc, seen
        if proc.poll() is not None or time.monotonic() > deadline:
            out, err = proc.communicate(timeout=5) if proc.poll() is not None else (b"", b"")
            _stop(proc)
            pytest.fail(f"the web viewer did not listen on {wait_ports}: {err.decode()[-500:]}")
        time.sleep(0.2)


def _stop(proc) -> None:
    import signal

    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.skipif(_viewer_command() is None, reason="the rerun viewer (rerun-sdk's CLI) is not installed")
def test_view_web_listens_on_loopback_only(rrd):
    web, grpc = _free_port(), _free_port()
    proc, seen = _serve(rrd, "--web-port", str(web), "--grpc-port", str(grpc), wait_ports=(web, grpc))
    try:
        print(f"listening (default --bind): {sorted(seen)}")
        assert seen and all(ipaddress.ip_address(a).is_loopback for a, _ in seen), seen
    finally:
        _stop(proc)
    assert not _listening(proc.pid)


@pytest.mark.skipif(_viewer_command() is None, reason="the rerun viewer (rerun-sdk's CLI) is not installed")
def test_view_web_bind_shares_on_purpose_with_a_warning(rrd):
    web, grpc = _free_port(), _free_port()
    proc, seen = _serve(rrd, "--web-port", str(web), "--grpc-port", str(grpc), "--bind", "0.0.0.0",
                        wait_ports=(web, grpc))
    try:
        print(f"listening (--bind 0.0.0.0): {sorted(seen)}")
        assert ("0.0.0.0", web) in seen
    finally:
        _stop(proc)
    err = proc.stderr.read().decode()
    warnings = [line for line in err.splitlines() if "warning: --bind 0.0.0.0" in line]
    assert len(warnings) == 1 and "without authentication" in warnings[0]


def test_is_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("127.1.2.3") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("192.168.1.10")


# ----------------------------------------------------------------------------------------------
# rerun's analytics

def test_viewer_environment_turns_rerun_analytics_off_unless_opted_in():
    env = _common.viewer_env({"PATH": "/bin", "FORCE_RERUN_ANALYTICS": "1"})
    assert env["CI"] == "1" and "FORCE_RERUN_ANALYTICS" not in env and env["PATH"] == "/bin"
    opted = {"PATH": "/bin", _common.ANALYTICS_OPT_IN: "1"}
    assert _common.viewer_env(opted) == opted


def test_view_starts_the_viewer_with_analytics_off(rrd, monkeypatch):
    calls = []
    monkeypatch.setattr("fgfusion.viz.cli._viewer_command", lambda: ["rerun"])
    monkeypatch.setattr(subprocess, "call", lambda cmd, **kw: calls.append((cmd, kw)) or 0)
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: calls.append((cmd, kw)))
    monkeypatch.setattr("fgfusion.viz.cli.has_display", lambda: True)
    monkeypatch.delenv(_common.ANALYTICS_OPT_IN, raising=False)
    assert main(["view", str(rrd), "--web"]) == 0
    assert main(["view", str(rrd)]) == 0
    for cmd, kw in calls:
        assert kw["env"]["CI"] == "1"
        assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"


@pytest.mark.skipif(_viewer_command() is None, reason="the rerun viewer (rerun-sdk's CLI) is not installed")
def test_rerun_itself_reports_its_analytics_disabled_in_the_viewer_environment(tmp_path):
    """rerun's own verdict (its debug log), so that a rerun whose switch changed fails here."""
    env = {**_common.viewer_env(), "RUST_LOG": "re_analytics=debug", "BROWSER": "true",
           "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "config"), "XDG_DATA_HOME": str(tmp_path / "data")}
    out = subprocess.run(_viewer_command() + ["analytics", "config"], env=env, capture_output=True, text=True,
                         timeout=60)
    assert "Analytics disabled" in out.stdout + out.stderr, out.stderr[-500:]


# ----------------------------------------------------------------------------------------------
# the main job under a socket guard

_GUARD = textwrap.dedent('''
    # installed by tests/test_local_only.py in every Python process of the run (PYTHONPATH)
    import ipaddress, os, socket, sys

    _LOG = os.environ["FGFUSION_SOCKET_GUARD_LOG"]
    _LOCAL_NAMES = {"localhost", "", None, socket.gethostname()}

    def _local(addr):
        if isinstance(addr, (str, bytes)):  # AF_UNIX
            return True
        host = addr[0]
        if host in _LOCAL_NAMES:
            return True
        try:
            return ipaddress.ip_address(host.split("%")[0]).is_loopback
        except ValueError:
            return False

    def _hook(event, args):
        if event in ("socket.connect", "socket.sendto", "socket.bind"):
            sock, addr = args[0], args[1]
            ok = _local(addr)
        elif event == "socket.getaddrinfo":
            addr = args[0]
            ok = addr in _LOCAL_NAMES or _local((addr, 0))
        else:
            return
        if not ok:
            with open(_LOG, "a") as f:
                f.write(f"{os.getpid()} {event} {addr!r}\\n")
            raise PermissionError(f"socket guard: {event} to {addr!r}")

    sys.addaudithook(_hook)
''')


def test_main_job_opens_no_socket_beyond_loopback(tmp_path):
    """`fgfusion bench` (the README's main job, on a short simulation) and its Dask variant
    (local cluster: scheduler, workers, dashboard) under an audit hook that refuses any socket
    connect / bind / send / name lookup beyond this machine, in every Python process."""
    guard = tmp_path / "guard"
    guard.mkdir()
    (guard / "sitecustomize.py").write_text(_GUARD)
    log = tmp_path / "violations.txt"
    env = {**os.environ, "PYTHONPATH": f"{guard}{os.pathsep}{REPO}", "FGFUSION_SOCKET_GUARD_LOG": str(log)}
    runs = [["bench", "--dataset", "sim:thesis:duration_s=20", "--methods", "ahrs-ekf,fuse-mtf,fg-batch,vqf"]]
    import importlib.util
    if importlib.util.find_spec("distributed") is not None:
        runs.append(["bench", "--dataset", "sim:thesis:duration_s=20", "--methods", "madgwick,mahony",
                     "--workers", "2", "--store", str(tmp_path / "s.jsonl"), "--json", str(tmp_path / "b.json")])
    for argv in runs:
        out = subprocess.run([sys.executable, "-m", "fgfusion.cli", *argv], env=env, capture_output=True,
                             text=True, timeout=600, cwd=tmp_path)
        assert out.returncode == 0, out.stderr[-2000:]
        assert not log.exists(), log.read_text()
    # the guard works: a connection to a non-loopback address is refused and logged
    probe = subprocess.run([sys.executable, "-c", "import socket; socket.create_connection(('192.0.2.1', 80), 0.1)"],
                           env=env, capture_output=True, text=True, timeout=60)
    assert probe.returncode != 0 and "socket guard" in probe.stderr
    assert "192.0.2.1" in log.read_text()
    if len(runs) > 1:
        assert len(json.loads((tmp_path / "b.json").read_text())["rows"]) == 2
