"""An emulated iNEMO V2 board on a pseudo-terminal, with injectable faults.

The board answers the protocol's commands (ACK/NACK as the firmware does), streams a motion
(an :class:`~fgfusion.types.ImuData` in the FRD body frame, by default the simulated thesis
experiment) converted to the board's sensor frame and units, and can inject faults: garbage
bytes, dropped, duplicated and truncated frames, stalls (the board hangs: no frames, commands
ignored) and disconnects (the pty is closed and a new one appears after a while, like an unplug
and replug; the board resets).

``port`` is a stable symlink to the current pty (like ``/dev/serial/by-id``), so a host can reopen
it after a replug. ``speed`` > 1 runs the board's clock faster than real time (tests).

Every streaming slot is logged in :attr:`InemoEmulator.sent` (:class:`SentFrame`) with its fate,
the ground truth the recorder tests compare against:

``ok``           written whole, followed by a frame or an ACK (the host can verify it);
``dup``          written twice (the copy has the same counter);
``dropped``      counter consumed, nothing written (an injected drop: a gap);
``unverifiable`` written whole but followed by injected garbage: without a checksum the host
                 cannot tell it from a truncated frame, so it may drop it;
``truncated``    written cut short (bytes lost);
``stalled``      the board was hung: counter consumed, nothing written;
``lost``         written, but still unread in the pty when it was unplugged (or the pty was full).
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import struct
import tempfile
import termios
import threading
import time
import tty
from dataclasses import dataclass, field

import numpy as np

from ..registry import parse_options
from ..types import ImuData
from . import protocol as p

log = logging.getLogger(__name__)

# The board's sensor axes as streamed vs the project's FRD body frame: the on-board AHRS uses
# (y, x, -z) of the streamed triads, a proper rotation (180° about (1,1,0)/√2) and its own inverse.
R_FRD_SENSOR = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

FIRMWARE_VERSION = "iNEMO Firmware_Version_2.2 (emulated)"
HARDWARE_VERSION = "iNEMO V2 STEVAL-MKI062V2 (emulated)"


@dataclass
class Faults:
    """What goes wrong, and when. Times are in seconds of the board's (simulated) clock.

    ``garbage_per_min``: bursts of 1..``garbage_max`` random bytes written after a frame;
    ``drop``, ``dup``, ``truncate``: per-frame probabilities; ``stalls``: (start_s, duration_s)
    the board hangs; ``disconnects``: (start_s, off_s) unplugged.
    """

    garbage_per_min: float = 0.0
    garbage_max: int = 40
    drop: float = 0.0
    dup: float = 0.0
    truncate: float = 0.0
    stalls: list[tuple[float, float]] = field(default_factory=list)
    disconnects: list[tuple[float, float]] = field(default_factory=list)

    @classmethod
    def parse(cls, text: str | None) -> Faults:
        """``"garbage=2,drop=0.01,dup=0.005,truncate=0,stall=120:3;300:1,disconnect=200:2"``
        (garbage in bursts per minute; several stalls or disconnects separated by ``;``)."""
        f = cls()
        if not text:
            return f
        for item in text.split(","):
            key, sep, value = item.partition("=")
            key = key.strip()
            if not sep:
                raise ValueError(f"faults {item!r}: expected key=value")
            if key in ("stall", "stalls", "disconnect", "disconnects"):
                spans = []
                for part in value.split(";"):
                    a, sep2, b = part.partition(":")
                    if not sep2:
                        raise ValueError(f"faults {key}={value!r}: expected START_S:DURATION_S")
                    spans.append((float(a), float(b)))
                setattr(f, "stalls" if key.startswith("stall") else "disconnects", spans)
            elif key in ("garbage", "garbage_per_min"):
                f.garbage_per_min = float(value)
            elif key in ("garbage_max", "drop", "dup", "truncate"):
                setattr(f, key, type(getattr(f, key))(parse_options(f"v={value}")["v"]))
            else:
                raise ValueError(f"faults: unknown key {key!r}; known: garbage, garbage_max, drop, "
                                 "dup, truncate, stall, disconnect")
        return f


@dataclass
class SentFrame:
    slot: int  # index of the board-clock sample slot (slot / rate_hz = board time)
    session: int  # increments at every acknowledged Start
    counter: int  # u16 as streamed
    payload: bytes  # the data frame's payload (counter + values), as streamed
    fate: str


def default_motion(seed: int = 0, duration_s: float = 600.0, rate_hz: float = 50.0) -> ImuData:
    """The simulated thesis experiment (FRD body), or a gentle synthetic motion if unavailable."""
    try:
        from ..sim.thesis import simulate_thesis
        return simulate_thesis(seed, duration_s=duration_s, rate_hz=rate_hz).imu
    except ImportError:  # pragma: no cover - the simulator is part of the package
        t = np.arange(int(duration_s * rate_hz) + 1) / rate_hz
        w = np.stack([0.3 * np.sin(0.5 * t), 0.2 * np.cos(0.3 * t), 0.1 * np.sin(0.1 * t)], 1)
        acc = np.tile([0.0, 0.0, -9.80665], (len(t), 1))
        mag = np.tile([20.0, 0.0, 40.0], (len(t), 1))
        return ImuData(t, w, acc, mag, frame="FRD")


class InemoEmulator:
    """The board. ``start()`` launches its thread; ``close()`` stops it and removes the pty.

    ``imu``: the motion to stream (FRD body frame, SI); it is replayed from the start and looped.
    ``first_counter``: the counter of the first frame after Start (1 on the real board; larger
    values exercise the u16 wrap in tests). ``mag_rate_hz``: the magnetometer's own rate (held
    values in between, as on the board); None = fresh every frame.
    """

    def __init__(self, imu: ImuData | None = None, *, faults: Faults | None = None, seed: int = 0,
                 speed: float = 1.0, first_counter: int = 1, mag_rate_hz: float | None = 30.0,
                 link_dir: str | None = None):
        if speed <= 0:
            raise ValueError(f"emulator speed: expected > 0, got {speed}")
        self.imu = imu
        self.faults = faults or Faults()
        self.seed = seed
        self.speed = float(speed)
        self.first_counter = int(first_counter)
        self.mag_rate_hz = mag_rate_hz
        self.rng = np.random.default_rng(seed)
        self._dir = link_dir or tempfile.mkdtemp(prefix="fgfusion-inemo-")
        self._own_dir = link_dir is None  # made here: removed by close(); a given one is the caller's
        self.port = os.path.join(self._dir, "ttyINEMO0")
        self.sent: list[SentFrame] = []
        self.events: list[tuple[float, str]] = []  # (board time s, what)
        self.commands: list[tuple[float, int]] = []  # (board time s, MSG_ID) received
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self._reset_board()
        self.session = 0
        self._units: dict[bool, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ---- lifecycle -----------------------------------------------------------------------------
    def open(self) -> InemoEmulator:
        """Create the pty and its link (``port``) without starting the board: a host may open it
        and send commands at once; they are answered when :meth:`start` runs."""
        if self._master < 0:
            self._plug()
        return self

    def start(self) -> InemoEmulator:
        if self.imu is None:
            self.imu = default_motion(self.seed)
        self.open()
        self._thread = threading.Thread(target=self._run, name="inemo-emulator", daemon=True)
        self._thread.start()
        return self

    def step(self, n_slots: int = 1) -> InemoEmulator:
        """Without the thread (after :meth:`open`, not :meth:`start`): read the host's commands,
        then run ``n_slots`` board slots. Tests use it for an exact interleaving of the host's
        commands with the board's frames."""
        if self._thread is not None:
            raise RuntimeError("step() drives an emulator without its thread; this one was started")
        if self.imu is None:
            self.imu = default_motion(self.seed)
        self.open()
        self._poll_input()
        for _ in range(n_slots):
            self._tick()
            self._slot += 1
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._unplug(drain_s=0.0)
        try:
            os.unlink(self.port)
        except FileNotFoundError:
            pass
        if self._own_dir:
            try:
                os.rmdir(self._dir)
            except OSError:  # gone already, or something else was put there: left as it is
                pass

    def __enter__(self) -> InemoEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def rate_hz(self) -> float:
        return float(self.mode.rate_hz)

    @property
    def board_time_s(self) -> float:
        return self._slot / self.rate_hz

    def summary(self) -> dict[str, int]:
        with self._lock:
            out: dict[str, int] = {}
            for s in self.sent:
                out[s.fate] = out.get(s.fate, 0) + 1
            return out

    # ---- the pty ------------------------------------------------------------------------------
    def _plug(self) -> None:
        self._master, self._slave = os.openpty()
        # raw: no echo, no CR/LF translation, no signals from 0x03 — the link is binary
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        tmp = self.port + ".new"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(self._slave), tmp)
        os.replace(tmp, self.port)
        self._in = p.FrameParser(mode=None, accept_commands=True)
        self._recent: list[tuple[int | None, int]] = []  # (index in sent or None, bytes) written

    def _unplug(self, drain_s: float) -> None:
        if self._master < 0:
            return
        # wait for the host to read what is in flight, then count what it never read as lost.
        # Bytes written to the master pass through the pty's flip buffer before FIONREAD sees
        # them (a kernel worker moves them; slow on a loaded machine): require "nothing unread"
        # to hold for 0.1 s
        deadline = time.monotonic() + drain_s
        unread, quiet_since = self._unread(), None
        while time.monotonic() < deadline:
            if unread > 0:
                quiet_since = None
            elif quiet_since is None:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since >= 0.1:
                break
            time.sleep(0.005)
            unread = self._unread()
        if unread > 0:
            with self._lock:
                for idx, nbytes in reversed(self._recent):
                    if unread <= 0:
                        break
                    if idx is not None and self.sent[idx].fate in ("ok", "dup", "unverifiable"):
                        self.sent[idx].fate = "lost"
                    unread -= nbytes
        # remove the link before closing: once closed, the pty's number can be reused at once by
        # another emulator (another process), and a host reopening the link would talk to it
        try:
            os.unlink(self.port)
        except FileNotFoundError:
            pass
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    def _unread(self) -> int:
        try:
            return struct.unpack("i", fcntl.ioctl(self._slave, termios.FIONREAD, b"\0\0\0\0"))[0]
        except OSError:
            return 0

    def _write(self, data: bytes, idx: int | None) -> bool:
        """Write all of ``data``, waiting while the pty is full (USB flow control: the board's
        clock falls behind and catches up in a burst); after 5 s the host is taken as not reading
        and the rest is lost (a cut frame)."""
        view, deadline = memoryview(data), time.monotonic() + 5.0
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    break
                select.select([], [self._master], [], 0.01)
            except OSError:
                break
        written = len(data) - len(view)
        self._recent.append((idx, written))
        if len(self._recent) > 4096:
            del self._recent[:2048]
        return not view

    # ---- the board ----------------------------------------------------------------------------
    def _reset_board(self) -> None:
        self.connected = False
        self.streaming = False
        self.mode = p.OutputMode()
        self._counter = 0
        self._n_left = 0
        if not hasattr(self, "_slot"):
            self._slot = 0

    def _reply(self, data: bytes) -> None:
        self._write(data, None)

    def _handle(self, fr: p.Frame) -> None:
        t = self.board_time_s
        self.commands.append((t, fr.msg_id))
        mid = fr.msg_id
        if fr.ctrl != p.CTRL_COMMAND:
            return
        if mid == p.MSG_CONNECT:
            self.connected = True
            return self._reply(p.ack(mid))
        if not self.connected:
            return self._reply(p.nack(mid, 5))
        if mid == p.MSG_DISCONNECT:
            self.connected = self.streaming = False
            return self._reply(p.ack(mid))
        if mid == p.MSG_FW_VERSION:
            return self._reply(p.ack(mid, FIRMWARE_VERSION.encode()))
        if mid == p.MSG_HW_VERSION:
            return self._reply(p.ack(mid, HARDWARE_VERSION.encode()))
        if mid == p.MSG_SET_OUTPUT:
            if self.streaming:
                return self._reply(p.nack(mid, 3))
            try:
                self.mode = p.OutputMode.decode(fr.payload)
            except ValueError:
                return self._reply(p.nack(mid, 2))
            return self._reply(p.ack(mid))
        if mid == p.MSG_GET_OUTPUT:
            return self._reply(p.ack(mid, self.mode.encode()))
        if mid == p.MSG_START:
            if self.mode.ahrs:
                return self._reply(p.nack(mid, 1))  # the emulator has no on-board AHRS
            self._reply(p.ack(mid))
            self.streaming = True
            self.session += 1
            self._counter = (self.first_counter - 1) & 0xFFFF
            self._n_left = self.mode.n_samples
            self.events.append((t, f"start session {self.session}"))
            return None
        if mid == p.MSG_STOP:
            self.streaming = False
            return self._reply(p.ack(mid))
        return self._reply(p.nack(mid, 1))

    def _units_for(self, raw: bool):
        if raw not in self._units:
            sc = p.Scale.for_mode(p.OutputMode(raw=raw))
            imu = self.imu
            gyr = sc.gyr_units(imu.gyr @ R_FRD_SENSOR.T)
            acc = sc.acc_units(imu.acc @ R_FRD_SENSOR.T)
            mag = sc.mag_units((imu.mag if imu.mag is not None else np.zeros_like(imu.acc)) @ R_FRD_SENSOR.T)
            cl = lambda a: np.clip(np.round(a), -32768, 32767).astype(int)  # noqa: E731
            self._units[raw] = (cl(acc), cl(gyr), cl(mag))
        return self._units[raw]

    def _sample(self, slot: int) -> p.RawSample:
        acc, gyr, mag = self._units_for(self.mode.raw)
        n = len(acc)
        k = slot % n
        if self.mag_rate_hz:
            # the magnetometer samples slower than the output: hold its last value
            km = int(np.floor(np.floor(slot * self.mag_rate_hz / self.rate_hz) * self.rate_hz
                              / self.mag_rate_hz)) % n
        else:
            km = k
        return p.RawSample(self._counter, tuple(acc[k]), tuple(gyr[k]), tuple(mag[km]),
                           pressure=10132, temperature=250)

    def _in_span(self, spans, t: float) -> tuple[float, float] | None:
        for a, d in spans:
            if a <= t < a + d:
                return a, d
        return None

    def _tick(self) -> None:
        """One board-clock slot: maybe unplug/replug, maybe stream one frame."""
        t = self.board_time_s
        f = self.faults
        off = self._in_span(f.disconnects, t)
        if off is not None and self._master >= 0:
            self.events.append((t, "unplugged"))
            self._unplug(drain_s=1.0)
            self._reset_board()
        elif off is None and self._master < 0 and not self._stop.is_set():
            self._plug()
            self.events.append((t, "replugged"))
        if self._master < 0:
            return
        hung = self._in_span(f.stalls, t) is not None
        if hung:
            self._discard_input()
        if not self.streaming:
            return
        self._counter = (self._counter + 1) & 0xFFFF
        s = self._sample(self._slot)
        frame = p.encode_data(self.mode, s)
        rec = SentFrame(self._slot, self.session, self._counter, frame[3:], "ok")
        with self._lock:
            self.sent.append(rec)
            idx = len(self.sent) - 1
        if hung:
            rec.fate = "stalled"
        elif self.rng.random() < f.drop:
            rec.fate = "dropped"
        elif self.rng.random() < f.truncate:
            rec.fate = "truncated"
            # the frame before a cut one cannot be verified either (its look-ahead may fail)
            prev = self._recent[-1][0] if self._recent else None
            if prev is not None and self.sent[prev].fate in ("ok", "dup"):
                self.sent[prev].fate = "unverifiable"
            self._write(frame[:int(self.rng.integers(1, len(frame)))], idx)
        else:
            if not self._write(frame, idx):
                rec.fate = "lost"
            elif self.rng.random() < f.dup:
                rec.fate = "dup"
                self._write(frame, idx)
            # garbage bursts, Poisson in time
            if f.garbage_per_min > 0 and self.rng.random() < f.garbage_per_min / 60.0 / self.rate_hz:
                g = self.rng.integers(0, 256, int(self.rng.integers(1, f.garbage_max + 1))).astype(np.uint8)
                self._write(g.tobytes(), None)
                if rec.fate in ("ok", "dup"):
                    rec.fate = "unverifiable"
        if self._n_left:
            self._n_left -= 1
            if self._n_left == 0:
                self.streaming = False

    def _discard_input(self) -> None:
        try:
            while os.read(self._master, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _poll_input(self) -> None:
        if self._master < 0:
            return
        if self._in_span(self.faults.stalls, self.board_time_s) is not None:
            return self._discard_input()
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # EIO: no process has the slave open (the emulator keeps it open, so rare)
        for fr in self._in.feed(data):
            self._handle(fr)

    def _run(self) -> None:
        dt = 1.0 / (self.rate_hz * self.speed)
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            self._poll_input()
            # catch up: several slots per wake-up when running fast
            n = 0
            while now >= next_t and n < 1000:
                self._tick()
                self._slot += 1
                next_t += dt
                n += 1
                dt = 1.0 / (self.rate_hz * self.speed)
            if self._master >= 0:
                timeout = max(0.0, min(next_t - time.monotonic(), 0.05))
                try:
                    select.select([self._master], [], [], timeout)
                except (OSError, ValueError):
                    time.sleep(timeout)
            else:
                time.sleep(max(0.0, min(next_t - time.monotonic(), 0.05)))
