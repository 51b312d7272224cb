"""The recorder: every sample to disk as it arrives, gaps counted, stalls and unplugs survived.

``Recorder(port, out).run()`` opens the port, runs the session handshake (Stop, Connect,
firmware version, Set output mode, Get output mode (checked), Start), and appends every data frame to ``out`` (format below,
loadable as ``inemo:FILE``). The file is flushed and fsynced at least every ``flush_interval_s``
(0.5 s), so a crash loses at most about half a second. When no data arrives for
``stall_timeout_s`` or the port disappears, the recorder closes it, reopens it (retrying until it
is back) and runs the handshake again: a new *session* starts (the board's counter restarts).
``stop()`` (thread-safe; the CLI calls it on Ctrl-C) ends the run with the file complete.

Log format (text, one record per line; a line cut by a crash is ignored by the loader)::

    #fgfusion-inemo-log 1
    #meta {"created_unix": …, "port": …, "body_frame": "inemo-sensor", …}
    S,<session>,<host_t>,<json: output mode, scale factors SI per unit, note>
    D,<session>,<index>,<counter>,<host_t>,ax,ay,az,gx,gy,gz,mx,my,mz,pressure,temperature
    G,<session>,<first_missing_index>,<n_missing>,<host_t>
    E,<host_t>,<kind>,<text>

``D`` rows hold the frame's integers exactly as streamed (board units, the board's sensor axes;
empty where the mode does not stream the block); ``index`` is the counter unwrapped within the
session; ``host_t`` is the host's wall clock (s, Unix) when the frame was read. ``G`` rows report
samples the counter skipped (dropped frames). ``E`` rows: reopen, stall, unplug, version, ….
"""

from __future__ import annotations

import json
import logging
import os
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import protocol as p
from .port import PortGone, open_port

log = logging.getLogger(__name__)

LOG_MAGIC = "#fgfusion-inemo-log 1"
BODY_FRAME = "inemo-sensor"
# a counter step this large (or backwards) is not a gap but a discontinuity: new session
MAX_GAP = 32768


@dataclass(frozen=True)
class Sample:
    """One recorded sample, SI, in the board's sensor frame (see docs/device.md)."""

    session: int
    index: int  # counter unwrapped within the session
    counter: int
    host_t: float  # host wall clock, s
    t: float  # board clock: index / rate_hz (s since the session's counter 0)
    acc: np.ndarray | None  # m/s², specific force
    gyr: np.ndarray | None  # rad/s
    mag: np.ndarray | None  # µT
    raw: p.RawSample


@dataclass
class RecordSummary:
    samples: int = 0
    sessions: int = 0
    gaps: int = 0
    missing: int = 0
    duplicates: int = 0
    ignored_before_start: int = 0
    discontinuities: int = 0
    late_starts: int = 0  # Start ACKs read after the command had timed out (a session started then)
    reopens: int = 0
    stalls: int = 0
    unplugs: int = 0
    firmware: str = ""
    parser: dict = field(default_factory=dict)
    gap_list: list = field(default_factory=list)  # (session, first_missing_index, n_missing)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["gap_list"] = [list(g) for g in self.gap_list]
        return d


class LogWriter:
    """Append-only writer of the log format; flushes and fsyncs every ``flush_interval_s``."""

    def __init__(self, path: str, meta: dict, flush_interval_s: float = 0.5):
        self.path = path
        new = not os.path.exists(path) or os.path.getsize(path) == 0
        # appending to an earlier recording: continue its session numbering
        self.last_session = 0
        if not new:
            with open(path, encoding="utf-8", errors="replace") as f:
                for line in f:
                    if line.startswith("S,"):
                        try:
                            self.last_session = max(self.last_session, int(line.split(",", 2)[1]))
                        except ValueError:
                            pass
        self.f = open(path, "a", encoding="utf-8", newline="\n")
        if not new:
            self.f.write("\n")  # end a line a crash may have cut, so records stay whole
        self.f.write(LOG_MAGIC + "\n")
        self.f.write("#meta " + json.dumps(meta, sort_keys=True) + "\n")
        self.flush_interval_s = flush_interval_s
        self._last_flush = 0.0
        self.flush(force=True)

    def session(self, sid: int, host_t: float, mode: p.OutputMode, scale: p.Scale, note: str = "") -> None:
        info = {"mode": mode.to_dict(), "scale": scale.to_dict(), "note": note}
        self.f.write(f"S,{sid},{host_t:.6f},{json.dumps(info, sort_keys=True)}\n")

    def sample(self, sid: int, index: int, host_t: float, s: p.RawSample) -> None:
        def tri(v):
            return "," .join(str(x) for x in v) if v is not None else ",,"
        pr = "" if s.pressure is None else str(s.pressure)
        te = "" if s.temperature is None else str(s.temperature)
        self.f.write(f"D,{sid},{index},{s.counter},{host_t:.6f},{tri(s.acc)},{tri(s.gyr)},{tri(s.mag)},"
                     f"{pr},{te}\n")

    def gap(self, sid: int, first_missing: int, n: int, host_t: float) -> None:
        self.f.write(f"G,{sid},{first_missing},{n},{host_t:.6f}\n")

    def event(self, host_t: float, kind: str, text: str = "") -> None:
        text = text.replace("\n", " ").replace("\r", " ")
        self.f.write(f"E,{host_t:.6f},{kind},{text}\n")

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.flush_interval_s:
            self.f.flush()
            try:
                os.fsync(self.f.fileno())
            except OSError:
                pass
            self._last_flush = now

    def close(self) -> None:
        if not self.f.closed:
            self.flush(force=True)
            self.f.close()


class _Session:
    def __init__(self, sid: int, mode: p.OutputMode):
        self.sid = sid
        self.mode = mode
        self.scale = p.Scale.for_mode(mode)
        self.unwrap = p.CounterUnwrapper()


class Recorder:
    """Record from ``port`` to ``out``. ``on_sample(Sample)`` is called for every sample written
    (live estimation); ``on_event(kind, text)`` for reopen/stall/unplug events. ``duration_s``
    (wall clock) or ``max_samples`` end the run; so does :meth:`stop`.
    """

    def __init__(self, port: str, out: str, *, mode: p.OutputMode | None = None,
                 duration_s: float | None = None, max_samples: int | None = None,
                 stall_timeout_s: float = 2.0, cmd_timeout_s: float = 0.5, reopen_backoff_s: float = 0.5,
                 flush_interval_s: float = 0.5,
                 on_sample: Callable[[Sample], None] | None = None,
                 on_event: Callable[[str, str], None] | None = None,
                 open_port_fn: Callable = open_port):
        self.port_path = port
        self.out = out
        self.mode = mode or p.OutputMode()
        self.duration_s = duration_s
        self.max_samples = max_samples
        self.stall_timeout_s = stall_timeout_s
        self.cmd_timeout_s = cmd_timeout_s
        self.reopen_backoff_s = reopen_backoff_s
        self.flush_interval_s = flush_interval_s
        self.on_sample = on_sample
        self.on_event = on_event
        self._open_port = open_port_fn
        self._stop = threading.Event()
        self.summary = RecordSummary()
        self.parser = p.FrameParser(mode=self.mode)
        self._port = None
        self._session: _Session | None = None
        self._next_sid = 1
        self._host_t = 0.0
        self._last_data = time.monotonic()
        self._starting = False  # Start sent, its ACK not yet read
        self._awaiting: int | None = None  # the command whose reply is being waited for

    # ---- control ------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _done(self, t_start: float | None) -> bool:
        if t_start is None:  # the final Stop: wait for its reply even while stopping
            return False
        if self._stop.is_set():
            return True
        if self.duration_s is not None and time.monotonic() - t_start >= self.duration_s:
            return True
        return self.max_samples is not None and self.summary.samples >= self.max_samples

    def _event(self, kind: str, text: str = "") -> None:
        log.info("%s %s", kind, text)
        self.w.event(time.time(), kind, text)
        if self.on_event is not None:
            self.on_event(kind, text)

    # ---- frames -------------------------------------------------------------------------------
    def _on_frames(self, frames: list[p.Frame]) -> list[p.Frame]:
        """Write data frames; return the control frames. In stream order: the session opens at
        Start's ACK, so data frames read with it (a board faster than the host: the ACK and its
        first frames in one read) are that session's first samples, not ignored (they were: lost
        with no gap to say so, the counter's first value unknown)."""
        ctrl = []
        for fr in frames:
            if fr.kind == "data":
                self._on_data(fr)
                continue
            if self._starting and fr.kind == "ack" and fr.msg_id == p.MSG_START:
                self._starting = False
                if self._awaiting != p.MSG_START:
                    # after its command timed out (a loaded host): the board streams since, so the
                    # session starts here too (its frames were ignored, with no gap to report them)
                    self.summary.late_starts += 1
                    self._event("late-start", "Start's ACK after the command timed out: a session from here")
                self._new_session("start" if self._awaiting == p.MSG_START else "start (late ACK)")
                self._last_data = time.monotonic()
            ctrl.append(fr)
        return ctrl

    def _new_session(self, note: str) -> None:
        self._session = _Session(self._next_sid, self.mode)
        self._next_sid += 1
        self.summary.sessions += 1
        self.w.session(self._session.sid, time.time(), self.mode, self._session.scale, note)

    def _on_data(self, fr: p.Frame) -> None:
        self._last_data = time.monotonic()
        ses = self._session
        if ses is None:
            self.summary.ignored_before_start += 1
            return
        try:
            raw = p.decode_data(ses.mode, fr.payload)
        except ValueError:  # a frame of another mode (cannot happen: the parser checks LEN)
            self.summary.ignored_before_start += 1
            return
        last = ses.unwrap.last_counter
        if last is not None and p.counter_delta(last, raw.counter) >= MAX_GAP:
            self.summary.discontinuities += 1
            self._event("discontinuity", f"session {ses.sid}: counter {last} -> {raw.counter}; "
                        "starting a new session")
            self._new_session(f"counter discontinuity after session {ses.sid}")
            ses = self._session
        idx, missing = ses.unwrap.push(raw.counter)
        if idx is None:
            self.summary.duplicates += 1
            return
        host_t = self._host_t
        if missing:
            self.summary.gaps += 1
            self.summary.missing += missing
            self.summary.gap_list.append((ses.sid, idx - missing, missing))
            self.w.gap(ses.sid, idx - missing, missing, host_t)
        self.w.sample(ses.sid, idx, host_t, raw)
        self.summary.samples += 1
        if self.on_sample is not None:
            sc = ses.scale
            self.on_sample(Sample(
                ses.sid, idx, raw.counter, host_t, idx / ses.mode.rate_hz,
                None if raw.acc is None else sc.acc_si(raw.acc),
                None if raw.gyr is None else sc.gyr_si(raw.gyr),
                None if raw.mag is None else sc.mag_si(raw.mag), raw))

    def _read(self, timeout: float) -> list[p.Frame]:
        data = self._port.read(4096, timeout)
        if not data:
            return []
        self._host_t = time.time()
        return self._on_frames(self.parser.feed(data))

    # ---- port and handshake --------------------------------------------------------------------
    def _close_port(self, why: str, end_of_stream: bool = True) -> None:
        """``end_of_stream``: the device is gone (or the recording ends): decide on the frame held
        for look-ahead and discard partial bytes. Otherwise (a stall, a failed handshake: the
        same device is reopened) keep the parser's bytes — a frame split across the close is
        completed by what is read after the reopen."""
        if self._port is not None:
            if end_of_stream:
                self._on_frames(self.parser.flush())
            self._port.close()
            self._port = None
            self._event("close", why)
        if end_of_stream:
            self.parser.reset()

    def _command(self, cmd: bytes, t_start: float | None) -> p.Frame | None:
        """Send ``cmd`` and wait for its ACK/NACK, recording data that arrives meanwhile."""
        mid = cmd[2]
        self._port.write(cmd)
        deadline = time.monotonic() + self.cmd_timeout_s
        self._awaiting = mid
        try:
            while time.monotonic() < deadline and not self._done(t_start):
                for fr in self._read(0.05):
                    if fr.msg_id == mid and fr.kind in ("ack", "nack"):
                        return fr
            return None
        finally:
            self._awaiting = None

    def _handshake(self, t_start: float) -> bool:
        # Stop first: a board left streaming would bury the Connect ACK (NACK "not connected" is
        # fine: the board was idle)
        r = self._command(p.cmd_stop(), t_start)
        if r is None:
            return False
        for cmd, what in ((p.cmd_connect(), "connect"), (p.cmd_firmware_version(), "version"),
                          (p.cmd_set_output(self.mode), "set output mode")):
            r = self._command(cmd, t_start)
            if r is None:
                self._event("no-reply", what)
                return False
            if r.kind == "nack":
                self._event("nack", f"{what}: {r.nack_error()}")
                if what != "version":
                    return False
            elif what == "version":
                self.summary.firmware = r.payload.decode("ascii", "replace")
                self._event("version", self.summary.firmware)
        # read the mode back: a board that ignored Set output mode would stream frames of
        # another length, which the parser would drop as garbage
        r = self._command(p.cmd_get_output(), t_start)
        if r is not None and r.kind == "ack":
            try:
                got = p.OutputMode.decode(r.payload)
            except ValueError as exc:
                got = None
                self._event("get-output", f"unreadable reply: {exc}")
            if got is not None and got != self.mode:
                self._event("mode-mismatch", f"asked {self.mode.to_dict()}, board has {got.to_dict()}")
                return False
        self.parser.mode = self.mode
        # the session opens at the ACK, in stream order (_on_frames): also one read after the
        # command timed out (the handshake then fails and is run again; Stop ends that session)
        self._starting = True
        r = self._command(p.cmd_start(), t_start)
        if r is not None and r.kind != "ack":
            self._starting = False  # (NACK: no start)
        if r is None or r.kind != "ack":
            self._event("no-start", "no reply" if r is None else r.nack_error())
            return False
        return True

    def _connect(self, t_start: float) -> bool:
        try:
            self._port = self._open_port(self.port_path)
        except PortGone as exc:
            log.debug("open failed: %s", exc)
            return False
        self._event("open", self.port_path)
        try:
            if self._handshake(t_start):
                return True
        except PortGone as exc:
            self._event("unplug", str(exc))
            self.summary.unplugs += 1
            self._close_port("device gone")
            self._session, self._starting = None, False
            return False
        self._close_port("handshake failed", end_of_stream=False)
        return False

    # ---- main loop ----------------------------------------------------------------------------
    def run(self) -> RecordSummary:
        meta = {"created_unix": time.time(), "port": self.port_path, "host": platform.node(),
                "body_frame": BODY_FRAME, "rate_hz": self.mode.rate_hz, "mode": self.mode.to_dict(),
                "writer": "fgfusion.device.recorder"}
        self.w = LogWriter(self.out, meta, self.flush_interval_s)
        self._next_sid = max(self._next_sid, self.w.last_session + 1)
        t_start = time.monotonic()
        first = True
        try:
            while not self._done(t_start):
                if self._port is None:
                    if not first:
                        self.summary.reopens += 1
                        self._stop.wait(self.reopen_backoff_s)
                        if self._done(t_start):
                            break
                    first = False
                    if not self._connect(t_start):
                        continue
                try:
                    self._read(0.1)
                except PortGone as exc:
                    self.summary.unplugs += 1
                    self._event("unplug", str(exc))
                    self._close_port("device gone")
                    self._session, self._starting = None, False  # the board resets when replugged
                    continue
                if time.monotonic() - self._last_data > self.stall_timeout_s:
                    self.summary.stalls += 1
                    self._event("stall", f"no data for {self.stall_timeout_s:g} s; reopening")
                    self._close_port("stall", end_of_stream=False)
                    continue
                self.w.flush()
        finally:
            if self._port is not None:
                try:
                    self._command(p.cmd_stop(), None)  # best effort; data until its ACK is recorded
                except PortGone:
                    pass
                self._close_port("end of recording")
            self.summary.parser = self.parser.stats.to_dict()
            self._event("end", json.dumps({k: v for k, v in self.summary.to_dict().items()
                                            if k != "gap_list"}, sort_keys=True))
            self.w.close()
        return self.summary


# ---- the plain line protocol ----------------------------------------------------------------------
LINE_LOG_MAGIC = "#fgfusion-line-log 1"


class LineRecorder:
    """Record a text-printing IMU (:mod:`fgfusion.device.lineproto`) to a log that loads as
    ``inemo:FILE`` too. Log records: ``L,<session>,<t_s>,<host_t>,gx,gy,gz,ax,ay,az,mx,my,mz``
    (SI, the device's own axes and clock) and ``E`` events as in the iNEMO log. No commands are
    sent; a stall or an unplug is survived by reopening, like :class:`Recorder`."""

    def __init__(self, port: str, out: str, *, duration_s: float | None = None,
                 max_samples: int | None = None, stall_timeout_s: float = 2.0,
                 reopen_backoff_s: float = 0.5, flush_interval_s: float = 0.5,
                 on_sample: Callable | None = None, units: dict | None = None,
                 open_port_fn: Callable = open_port):
        from .lineproto import LineParser
        self.port_path, self.out = port, out
        self.duration_s, self.max_samples = duration_s, max_samples
        self.stall_timeout_s, self.reopen_backoff_s = stall_timeout_s, reopen_backoff_s
        self.flush_interval_s = flush_interval_s
        self.on_sample = on_sample
        self._open_port = open_port_fn
        self.parser = LineParser()
        if units:
            self.parser.set_units(**units)
        self._stop = threading.Event()
        self.summary = RecordSummary()

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> RecordSummary:
        meta = {"created_unix": time.time(), "port": self.port_path, "host": platform.node(),
                "protocol": "line", "writer": "fgfusion.device.recorder.LineRecorder"}
        new = not os.path.exists(self.out) or os.path.getsize(self.out) == 0
        f = open(self.out, "a", encoding="utf-8", newline="\n")
        if not new:
            f.write("\n")
        f.write(LINE_LOG_MAGIC + "\n#meta " + json.dumps(meta, sort_keys=True) + "\n")
        last_flush, t_start, port, last_data = 0.0, time.monotonic(), None, time.monotonic()

        def event(kind, text=""):
            f.write(f"E,{time.time():.6f},{kind},{text}\n")

        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if self.duration_s is not None and now - t_start >= self.duration_s:
                    break
                if self.max_samples is not None and self.summary.samples >= self.max_samples:
                    break
                if port is None:
                    try:
                        port = self._open_port(self.port_path)
                        event("open", self.port_path)
                        last_data = time.monotonic()
                    except PortGone:
                        self._stop.wait(self.reopen_backoff_s)
                        self.summary.reopens += 1
                        continue
                try:
                    data = port.read(4096, 0.1)
                except PortGone as exc:
                    self.summary.unplugs += 1
                    event("unplug", str(exc))
                    port.close()
                    port = None
                    continue
                if data:
                    last_data = time.monotonic()
                    host_t = time.time()
                    for s in self.parser.feed(data, host_t):
                        mag = s.mag if s.mag is not None else (np.nan,) * 3
                        vals = ",".join(repr(float(x)) for x in (*s.gyr, *s.acc, *mag))
                        f.write(f"L,{s.session},{float(s.t)!r},{host_t:.6f},{vals}\n")
                        self.summary.samples += 1
                        if self.on_sample is not None:
                            self.on_sample(s)
                elif time.monotonic() - last_data > self.stall_timeout_s:
                    self.summary.stalls += 1
                    event("stall", f"no data for {self.stall_timeout_s:g} s; reopening")
                    port.close()
                    port = None
                    continue
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    f.flush()
                    os.fsync(f.fileno())
                    last_flush = time.monotonic()
        finally:
            if port is not None:
                port.close()
            self.summary.sessions = self.parser.stats.sessions
            self.summary.duplicates = self.parser.stats.duplicates
            self.summary.parser = self.parser.stats.to_dict()
            event("end", json.dumps(self.summary.to_dict(), sort_keys=True))
            f.flush()
            os.fsync(f.fileno())
            f.close()
        return self.summary
