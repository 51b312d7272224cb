"""The iNEMO V2 (STEVAL-MKI062V2) serial protocol: frames, commands, data decoding, SI scaling.

Facts from ST's UM1017 and the V2.2 firmware (see ``docs/device.md``). A frame is
``CTRL LEN MSG_ID payload…`` with ``LEN = 1 + len(payload)``, multi-byte fields big-endian, and
there is **no sync byte and no checksum**. :class:`FrameParser` therefore accepts a frame only if

1. its header is plausible: a known CTRL value, ``1 ≤ LEN ≤ 62``, a MSG_ID known for that frame
   type, the length that MSG_ID implies (ACK ``LEN = 1`` except for replies carrying data, NACK
   ``LEN = 2`` with a known error code, a data frame's LEN equal to the configured output mode's);
2. for data frames, the bytes right after it begin another plausible header (*look-ahead*) and no
   other header starts inside it: a frame truncated (bytes lost) and continued by another would
   otherwise be read as one frame with a foreign tail. A good frame followed by garbage is
   therefore dropped too: without a checksum it cannot be told from a truncated one. A data
   frame at the end of the buffer is held until the next header arrives, or until
   :meth:`FrameParser.flush` (end of stream), so data is delayed by one frame (20 ms at 50 Hz).
3. for data frames, the u16 sample counter continues the last accepted one
   (``0 ≤ Δ ≤ sync_counter_step``, Δ = 0 being a duplicate the caller drops), or else the next
   frame is a data frame continuing *this* one (a restart or a long gap: garbage would have to
   fake two counters), or a reply (a board resuming after a hang answers the host's command right
   after its first frame: nothing follows to continue the counter). One wrong counter therefore
   never locks out later frames.

Control frames (ACK/NACK/commands) are accepted without look-ahead: the other side is waiting.
A candidate failing a check loses its first byte and the parser retries (resynchronisation).
Random bytes pass the header and the look-ahead with probability ≈ 2⁻⁴⁸ per position.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

# ---- frame types (CTRL byte) -------------------------------------------------------------------
CTRL_COMMAND = 0x20  # host -> board, ACK required
CTRL_DATA = 0x40  # streamed sample
CTRL_DATA_QOS1 = 0x41  # data frame with QoS 1 (seen in the firmware; accepted as data)
CTRL_ACK = 0x80
CTRL_NACK = 0xC0
KNOWN_CTRL = (CTRL_COMMAND, CTRL_DATA, CTRL_DATA_QOS1, CTRL_ACK, CTRL_NACK)
MAX_LEN = 62  # one USB packet (64 bytes) minus CTRL and LEN

# ---- message ids -------------------------------------------------------------------------------
MSG_CONNECT = 0x00
MSG_DISCONNECT = 0x01
MSG_LED = 0x02
MSG_FW_VERSION = 0x13
MSG_HW_VERSION = 0x14
MSG_SET_PARAM = 0x20
MSG_GET_PARAM = 0x21
MSG_RESTORE_PARAM = 0x22
MSG_SET_OUTPUT = 0x50
MSG_GET_OUTPUT = 0x51
MSG_START = 0x52  # data frames carry this id too
MSG_STOP = 0x53
KNOWN_MSG = (MSG_CONNECT, MSG_DISCONNECT, MSG_LED, MSG_FW_VERSION, MSG_HW_VERSION, MSG_SET_PARAM,
             MSG_GET_PARAM, MSG_RESTORE_PARAM, MSG_SET_OUTPUT, MSG_GET_OUTPUT, MSG_START, MSG_STOP)
MSG_NAMES = {MSG_CONNECT: "connect", MSG_DISCONNECT: "disconnect", MSG_LED: "led",
             MSG_FW_VERSION: "firmware version", MSG_HW_VERSION: "hardware version",
             MSG_SET_PARAM: "set parameter", MSG_GET_PARAM: "get parameter",
             MSG_RESTORE_PARAM: "restore parameter", MSG_SET_OUTPUT: "set output mode",
             MSG_GET_OUTPUT: "get output mode", MSG_START: "start", MSG_STOP: "stop"}

# ---- NACK error codes --------------------------------------------------------------------------
NACK_ERRORS = {0: "forbidden", 1: "unsupported", 2: "value out of range", 3: "not executable",
               4: "wrong syntax", 5: "not connected"}

# ---- output rates (FREQ bits 5..3) -------------------------------------------------------------
FREQ_CODES = {1: 0, 10: 1, 25: 2, 50: 3, 30: 4, 100: 5, 400: 6}  # Hz -> FQ code (4..6: fw 2.2)
FREQ_HZ = {v: k for k, v in FREQ_CODES.items()}

# ---- scale factors -----------------------------------------------------------------------------
G0 = 9.80665  # m/s² per g (standard gravity)
DEG = math.pi / 180.0
# raw gyro sensitivities, LSB per °/s: LPR430AL (roll, pitch = x, y) and LY330ALH (yaw = z)
RAW_GYRO_LSB_PER_DPS = (4.13, 4.13, 4.62)
# raw magnetometer gains at ±1.3 G (LSM303DLH): LSB per gauss, x, y, z
RAW_MAG_LSB_PER_GAUSS = (1055.0, 1055.0, 950.0)
UT_PER_GAUSS = 100.0


@dataclass(frozen=True)
class OutputMode:
    """The output-mode settings (``Set output mode`` payload ``SEL FREQ N_hi N_lo``).

    ``raw``: ADC values without the board's calibration (gyro offsets are *not* removed).
    ``rate_hz``: one of :data:`FREQ_CODES`; ``n_samples`` 0 = stream until Stop.
    """

    acc: bool = True
    gyro: bool = True
    mag: bool = True
    pressure: bool = False
    temperature: bool = False
    ahrs: bool = False
    raw: bool = True
    rate_hz: int = 50
    n_samples: int = 0

    def __post_init__(self) -> None:
        if self.rate_hz not in FREQ_CODES:
            raise ValueError(f"output mode rate_hz: {self.rate_hz} Hz is not one of "
                             f"{sorted(FREQ_CODES)}")
        if not 0 <= self.n_samples <= 0xFFFF:
            raise ValueError(f"output mode n_samples: {self.n_samples} not in 0..65535")
        if self.ahrs and self.raw:
            raise ValueError("output mode: the on-board AHRS output needs calibrated mode (raw=False)")
        if self.data_len > MAX_LEN:
            raise ValueError(f"output mode: frame LEN {self.data_len} exceeds {MAX_LEN}")

    @property
    def sel(self) -> int:
        # bits 7 -> 0: AHRS | 0 | Raw | Acc | Gyro | Mag | Pressure | Temp
        return ((self.ahrs << 7) | (self.raw << 5) | (self.acc << 4) | (self.gyro << 3)
                | (self.mag << 2) | (self.pressure << 1) | int(self.temperature))

    @property
    def freq(self) -> int:
        return FREQ_CODES[self.rate_hz] << 3  # OT (bits 2..0) = 0: USB

    def encode(self) -> bytes:
        return bytes([self.sel, self.freq]) + struct.pack(">H", self.n_samples)

    @classmethod
    def decode(cls, payload: bytes) -> OutputMode:
        if len(payload) != 4:
            raise ValueError(f"output mode payload: expected 4 bytes, got {len(payload)}")
        sel, freq = payload[0], payload[1]
        fq, ot = (freq >> 3) & 0x7, freq & 0x7
        if fq not in FREQ_HZ:
            raise ValueError(f"output mode FREQ byte 0x{freq:02x}: unknown rate code {fq}")
        if ot != 0:
            raise ValueError(f"output mode FREQ byte 0x{freq:02x}: output target {ot} is not USB (0)")
        if sel & 0x40:
            raise ValueError(f"output mode SEL byte 0x{sel:02x}: reserved bit 6 set")
        return cls(acc=bool(sel & 0x10), gyro=bool(sel & 0x08), mag=bool(sel & 0x04),
                   pressure=bool(sel & 0x02), temperature=bool(sel & 0x01), ahrs=bool(sel & 0x80),
                   raw=bool(sel & 0x20), rate_hz=FREQ_HZ[fq], n_samples=struct.unpack(">H", payload[2:])[0])

    @property
    def data_len(self) -> int:
        """LEN of a data frame in this mode (MSG_ID + counter + enabled blocks)."""
        return (1 + 2 + 6 * (self.acc + self.gyro + self.mag) + 2 * self.pressure
                + 2 * self.temperature + 28 * self.ahrs)

    @property
    def struct_format(self) -> str:
        fmt = ">H" + "3h" * (self.acc + self.gyro + self.mag)
        fmt += "H" * self.pressure + "h" * self.temperature + "7f" * self.ahrs
        return fmt

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("acc", "gyro", "mag", "pressure", "temperature", "ahrs",
                                              "raw", "rate_hz", "n_samples")}


@dataclass(frozen=True)
class Frame:
    ctrl: int
    msg_id: int
    payload: bytes = b""

    @property
    def kind(self) -> str:
        return {CTRL_COMMAND: "command", CTRL_DATA: "data", CTRL_DATA_QOS1: "data",
                CTRL_ACK: "ack", CTRL_NACK: "nack"}[self.ctrl]

    def encode(self) -> bytes:
        return encode_frame(self.ctrl, self.msg_id, self.payload)

    def nack_error(self) -> str:
        return NACK_ERRORS.get(self.payload[0], "?") if self.payload else "?"


def encode_frame(ctrl: int, msg_id: int, payload: bytes = b"") -> bytes:
    if len(payload) + 1 > MAX_LEN:
        raise ValueError(f"frame payload: {len(payload)} bytes exceeds {MAX_LEN - 1}")
    return bytes([ctrl, 1 + len(payload), msg_id]) + bytes(payload)


def command(msg_id: int, payload: bytes = b"") -> bytes:
    """A host command frame (CTRL 0x20, ACK required)."""
    return encode_frame(CTRL_COMMAND, msg_id, payload)


# the host's commands without a payload, each ``command`` of its message id
cmd_connect, cmd_disconnect, cmd_firmware_version, cmd_hardware_version, cmd_get_output, cmd_start, cmd_stop = (
    functools.partial(command, m)
    for m in (MSG_CONNECT, MSG_DISCONNECT, MSG_FW_VERSION, MSG_HW_VERSION, MSG_GET_OUTPUT, MSG_START, MSG_STOP))


def cmd_set_output(mode: OutputMode) -> bytes:
    return command(MSG_SET_OUTPUT, mode.encode())


def ack(msg_id: int, payload: bytes = b"") -> bytes:
    return encode_frame(CTRL_ACK, msg_id, payload)


def nack(msg_id: int, error: int) -> bytes:
    return encode_frame(CTRL_NACK, msg_id, bytes([error]))


# ---- data frames -------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawSample:
    """One data frame's integers, as streamed (sensor frame of the board, board units)."""

    counter: int
    acc: tuple[int, int, int] | None = None
    gyr: tuple[int, int, int] | None = None
    mag: tuple[int, int, int] | None = None
    pressure: int | None = None
    temperature: int | None = None
    ahrs: tuple[float, ...] | None = None  # roll, pitch, yaw (deg), q (scalar first) — (check)


def encode_data(mode: OutputMode, sample: RawSample, ctrl: int = CTRL_DATA) -> bytes:
    """A data frame (what the board streams), for the emulator and tests."""
    values: list = [sample.counter & 0xFFFF]
    for on, v in ((mode.acc, sample.acc), (mode.gyro, sample.gyr), (mode.mag, sample.mag)):
        if on:
            values.extend(v)
    if mode.pressure:
        values.append(sample.pressure)
    if mode.temperature:
        values.append(sample.temperature)
    if mode.ahrs:
        values.extend(sample.ahrs)
    return encode_frame(ctrl, MSG_START, struct.pack(mode.struct_format, *values))


def decode_data(mode: OutputMode, payload: bytes) -> RawSample:
    if len(payload) + 1 != mode.data_len:
        raise ValueError(f"data frame: LEN {len(payload) + 1} does not match the output mode's "
                         f"{mode.data_len}")
    v = struct.unpack(mode.struct_format, payload)
    i = 1
    out: dict = {"counter": v[0]}
    for on, key in ((mode.acc, "acc"), (mode.gyro, "gyr"), (mode.mag, "mag")):
        if on:
            out[key] = tuple(v[i:i + 3])
            i += 3
    if mode.pressure:
        out["pressure"] = v[i]
        i += 1
    if mode.temperature:
        out["temperature"] = v[i]
        i += 1
    if mode.ahrs:
        out["ahrs"] = tuple(v[i:i + 7])
    return RawSample(**out)


@dataclass(frozen=True)
class Scale:
    """Board units -> SI, per axis: ``si = (value - offset) * factor``.

    Calibrated mode: acc mg, gyro whole °/s, mag mgauss. Raw mode: acc LSB = mg at ±2 g, gyro ADC
    counts (4.13 LSB/(°/s) x, y; 4.62 z) with the zero-rate level NOT removed (``gyr_offset``
    defaults to 0: estimate the bias), mag LSB at ±1.3 G (1055 LSB/G x, y; 950 z).
    """

    acc: tuple[float, float, float]  # m/s² per unit
    gyr: tuple[float, float, float]  # rad/s per unit
    mag: tuple[float, float, float]  # µT per unit
    gyr_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # units

    @classmethod
    def for_mode(cls, mode: OutputMode) -> Scale:
        acc = (G0 * 1e-3,) * 3  # mg (raw at ±2 g: 1 LSB = 1 mg)
        if mode.raw:
            gyr = tuple(DEG / s for s in RAW_GYRO_LSB_PER_DPS)
            mag = tuple(UT_PER_GAUSS / s for s in RAW_MAG_LSB_PER_GAUSS)
        else:
            gyr = (DEG,) * 3  # whole °/s
            mag = (0.1,) * 3  # 1 mG = 0.1 µT
        return cls(acc=acc, gyr=gyr, mag=mag)

    def to_dict(self) -> dict:
        return {"acc_m_s2_per_unit": list(self.acc), "gyr_rad_s_per_unit": list(self.gyr),
                "mag_uT_per_unit": list(self.mag), "gyr_offset_units": list(self.gyr_offset)}

    @classmethod
    def from_dict(cls, d: dict) -> Scale:
        return cls(acc=tuple(d["acc_m_s2_per_unit"]), gyr=tuple(d["gyr_rad_s_per_unit"]),
                   mag=tuple(d["mag_uT_per_unit"]), gyr_offset=tuple(d.get("gyr_offset_units", (0, 0, 0))))

    def acc_si(self, raw: np.ndarray) -> np.ndarray:
        return np.asarray(raw, dtype=float) * np.asarray(self.acc)

    def gyr_si(self, raw: np.ndarray) -> np.ndarray:
        return (np.asarray(raw, dtype=float) - np.asarray(self.gyr_offset)) * np.asarray(self.gyr)

    def mag_si(self, raw: np.ndarray) -> np.ndarray:
        return np.asarray(raw, dtype=float) * np.asarray(self.mag)

    def acc_units(self, si: np.ndarray) -> np.ndarray:
        return np.asarray(si, dtype=float) / np.asarray(self.acc)

    def gyr_units(self, si: np.ndarray) -> np.ndarray:
        return np.asarray(si, dtype=float) / np.asarray(self.gyr) + np.asarray(self.gyr_offset)

    def mag_units(self, si: np.ndarray) -> np.ndarray:
        return np.asarray(si, dtype=float) / np.asarray(self.mag)


# ---- streaming parser --------------------------------------------------------------------------
_ACK_REPLY_LEN = {MSG_GET_OUTPUT: (5, 5), MSG_FW_VERSION: (1, MAX_LEN), MSG_HW_VERSION: (1, MAX_LEN),
                  MSG_GET_PARAM: (2, MAX_LEN)}


@dataclass
class ParserStats:
    frames: int = 0
    data_frames: int = 0
    dropped_bytes: int = 0
    resyncs: int = 0  # times the parser lost and regained sync
    rejected_counter: int = 0  # candidates rejected by the counter check

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class FrameParser:
    """Incremental, resynchronising parser of board -> host frames (see the module docstring).

    ``feed(data)`` returns the frames completed so far; it never raises on any input. ``mode``
    fixes the data-frame length (set it when you send Set output mode). ``sync_counter_step``:
    at :meth:`flush` a held data frame must continue the counter by at most this; call
    :meth:`expect_restart` after sending Start (the counter restarts).
    Host commands (CTRL 0x20) are parsed when ``accept_commands`` (the emulator's side).
    """

    mode: OutputMode | None = field(default_factory=OutputMode)
    sync_counter_step: int = 64
    accept_commands: bool = False
    stats: ParserStats = field(default_factory=ParserStats)

    def __post_init__(self) -> None:
        self._buf = bytearray()
        self._last_counter: int | None = None
        self._in_sync = False

    def expect_restart(self, first_counter: int | None = 1) -> None:
        """The next data frame's counter (a new Start restarts it at 1); None: unknown."""
        self._last_counter = None if first_counter is None else (first_counter - 1) & 0xFFFF

    def reset(self) -> None:
        """Discard buffered bytes and the counter (e.g. after reopening the port)."""
        self._buf.clear()
        self._last_counter = None
        self._in_sync = False

    @property
    def pending(self) -> int:
        return len(self._buf)

    # header check: returns the frame length if bytes [i:] start a plausible header, 0 if they
    # cannot, -1 if more bytes are needed to tell
    def _header(self, i: int) -> int:
        buf = self._buf
        n = len(buf) - i
        if n < 1:
            return -1
        ctrl = buf[i]
        if ctrl not in KNOWN_CTRL or (ctrl == CTRL_COMMAND and not self.accept_commands):
            return 0
        if n < 2:
            return -1
        ln = buf[i + 1]
        if not 1 <= ln <= MAX_LEN:
            return 0
        if ctrl in (CTRL_DATA, CTRL_DATA_QOS1):
            want = self.mode.data_len if self.mode is not None else None
            if want is not None and ln != want:
                return 0
        elif ctrl == CTRL_NACK and ln != 2:
            return 0
        if n < 3:
            return -1
        mid = buf[i + 2]
        if mid not in KNOWN_MSG:
            return 0
        if ctrl in (CTRL_DATA, CTRL_DATA_QOS1):
            if mid != MSG_START:
                return 0
        elif ctrl == CTRL_ACK:
            lo, hi = _ACK_REPLY_LEN.get(mid, (1, 1))
            if not lo <= ln <= hi:
                return 0
        elif ctrl == CTRL_NACK:
            if n < 4:
                return -1
            if buf[i + 3] not in NACK_ERRORS:
                return 0
        elif ctrl == CTRL_COMMAND:
            if mid == MSG_SET_OUTPUT and ln != 5:
                return 0
            if mid in (MSG_CONNECT, MSG_DISCONNECT, MSG_START, MSG_STOP, MSG_FW_VERSION,
                       MSG_HW_VERSION, MSG_GET_OUTPUT) and ln != 1:
                return 0
        return ln + 2

    def _take(self, length: int) -> Frame:
        buf = self._buf
        f = Frame(buf[0], buf[2], bytes(buf[3:length]))
        del buf[:length]
        self.stats.frames += 1
        if f.kind == "data":
            self.stats.data_frames += 1
            self._last_counter = (f.payload[0] << 8) | f.payload[1]
        if not self._in_sync:
            self._in_sync = True
        return f

    def _drop(self) -> None:
        del self._buf[:1]
        self.stats.dropped_bytes += 1
        if self._in_sync:
            self._in_sync = False
            self.stats.resyncs += 1

    def _counter_step(self, payload: bytes) -> int | None:
        if self._last_counter is None:
            return None
        return (((payload[0] << 8) | payload[1]) - self._last_counter) & 0xFFFF

    def _suspect_inside(self, length: int, final: bool = False) -> bool | None:
        """Does another frame's header start inside the data-frame candidate at 0? That is what a
        frame truncated (bytes lost) and continued by another looks like. Any data header counts
        (from byte 1); a plain ACK/NACK header (``80 01 id``, ``C0 02 id err``) counts from byte 5
        on and only if a plausible header follows it: its three bytes occur inside real samples
        about once in 10⁴ frames (a value ending in 0x80 and one of 256..511). None: cannot tell
        yet. ``final``: nothing will follow (flush); a lone trailing CTRL byte is then not suspect."""
        buf = self._buf
        for j in range(1, length):
            c = buf[j]
            is_data = c in (CTRL_DATA, CTRL_DATA_QOS1)
            if not (is_data or (j >= 5 and c in (CTRL_ACK, CTRL_NACK)
                                and (j + 1 >= len(buf) or buf[j + 1] <= 2))):
                # (ACKs carrying a reply — version text, parameters — only answer a request)
                continue
            h = self._header(j)
            if h < 0:
                if not final:
                    return None
                if len(buf) - j >= 2:
                    return True  # CTRL and a matching LEN, cut by the end of the stream
                continue
            if h == 0:
                continue
            if is_data:
                return True
            after = self._header(j + h)
            if after > 0:
                return True
            if after < 0:
                return True if final else None
        return False

    def feed(self, data: bytes | bytearray | Iterable[int]) -> list[Frame]:
        self._buf.extend(data)
        out: list[Frame] = []
        buf = self._buf
        while buf:
            length = self._header(0)
            if length == 0:
                self._drop()
                continue
            if length < 0 or len(buf) < length:
                break  # need more bytes
            if buf[0] not in (CTRL_DATA, CTRL_DATA_QOS1):
                # control frames are short and answer a command the host just sent: accept them
                # without waiting for a look-ahead (the host would wait for the ACK forever);
                # a version reply must be printable text
                if (buf[0] == CTRL_ACK and buf[2] in (MSG_FW_VERSION, MSG_HW_VERSION)
                        and not all(32 <= b < 127 for b in buf[3:length])):
                    self._drop()
                    continue
                out.append(self._take(length))
                continue
            nxt = self._header(length)
            if nxt < 0:
                break  # hold it until the next header is readable (or flush)
            if nxt == 0:
                # followed by bytes that are no frame: a good frame followed by garbage cannot be
                # told from a truncated frame followed by a fragment of another (no checksum)
                self._drop()
                continue
            inside = self._suspect_inside(length)
            if inside is None:
                break
            if inside:
                self._drop()
                continue
            step = self._counter_step(buf[3:5])
            if step is None or step > self.sync_counter_step:
                # the counter does not continue: accept only if the next frame continues this one
                # (a restart or a long gap); garbage would have to fake two counters. Or when a
                # reply follows it: a board resuming after a hang (counter run on) that answers the
                # command the host has just sent, e.g. a retried handshake's Stop, sends nothing
                # after that reply to continue the counter (garbage would have to fake a data
                # header exactly one frame before a reply's plausible header)
                if buf[length] in (CTRL_ACK, CTRL_NACK):
                    out.append(self._take(length))
                    continue
                if buf[length] not in (CTRL_DATA, CTRL_DATA_QOS1):
                    self.stats.rejected_counter += 1
                    self._drop()
                    continue
                if len(buf) < length + 5:
                    break
                c0 = (buf[3] << 8) | buf[4]
                c1 = (buf[length + 3] << 8) | buf[length + 4]
                if (c1 - c0) & 0xFFFF > self.sync_counter_step:
                    self.stats.rejected_counter += 1
                    self._drop()
                    continue
            out.append(self._take(length))
        return out

    def flush(self) -> list[Frame]:
        """End of stream (port closed): decide on the held bytes as if nothing will follow.

        A data frame at the very end is accepted if its counter advanced by at most
        ``sync_counter_step`` and no other header starts inside it; the rest is discarded.
        Residual risk, documented: a frame truncated by the unplug and followed by exactly the
        right number of bytes of another one is not detectable without a checksum."""
        out = self.feed(b"")
        buf = self._buf
        while buf:
            length = self._header(0)
            if length <= 0 or len(buf) < length:
                self._drop()
                continue
            if buf[0] not in (CTRL_DATA, CTRL_DATA_QOS1):
                out.append(self._take(length))
                continue
            step = self._counter_step(buf[3:5])
            if step is not None and step > self.sync_counter_step:
                self.stats.rejected_counter += 1
                self._drop()
            elif self._suspect_inside(length, final=True):
                self._drop()
            else:
                out.append(self._take(length))
            out.extend(self.feed(b""))
        self._in_sync = False
        return out


def counter_delta(prev: int, cur: int) -> int:
    """Forward distance between two u16 counters (0 = the same sample again)."""
    return (cur - prev) % 65536


@dataclass
class CounterUnwrapper:
    """u16 counter -> monotonically increasing sample index (from the first counter seen).

    ``push(counter)`` returns ``(index, missing)`` with ``missing`` the number of samples the
    counter skipped (a gap), or ``(None, 0)`` for a duplicate (same counter again).
    """

    last_counter: int | None = None
    index: int | None = None

    def push(self, counter: int) -> tuple[int | None, int]:
        if self.last_counter is None:
            self.last_counter, self.index = counter, counter
            return self.index, 0
        d = counter_delta(self.last_counter, counter)
        if d == 0:
            return None, 0
        self.last_counter = counter
        self.index += d
        return self.index, d - 1
