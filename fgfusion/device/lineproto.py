"""A plain line protocol for the many hobby IMUs that print text: CSV lines
``t,gx,gy,gz,ax,ay,az[,mx,my,mz]`` with a unit header.

Header (either form, any time; it applies to the lines after it)::

    t[s],gx[deg/s],gy[deg/s],gz[deg/s],ax[g],ay[g],az[g],mx[uT],my[uT],mz[uT]
    # units: t=ms gyr=dps acc=m/s2 mag=mG

Units understood: time ``s ms us``; gyro ``rad/s deg/s dps °/s mdps``; accelerometer
``m/s2 m/s^2 m/s² g mg``; magnetometer ``uT µT nT mT T G gauss mG mgauss``. Without a header the
values are taken as SI (s, rad/s, m/s², µT) and a warning is logged once.

:class:`LineParser` ``feed(bytes)`` returns :class:`LineSample` (SI) for each complete, valid
line; it never raises. A line is rejected (counted in ``stats``) unless it has 7 or 10 finite
numbers; a time stamp equal to the previous one is a duplicate (dropped). A time stamp that does
not continue the previous one (``0 < Δt ≤ max_dt_s``) is held until the next line continues it
(then a backwards step starts a new *session*: the device restarted), else discarded — garbage
glued to the front of a line changes its time stamp (``"-" + "3.2"``). The first line of a stream
therefore appears with the second.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

_TIME = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}
_GYR = {"rad/s": 1.0, "deg/s": math.pi / 180, "dps": math.pi / 180, "°/s": math.pi / 180,
        "mdps": math.pi / 180e3}
_ACC = {"m/s2": 1.0, "m/s^2": 1.0, "m/s²": 1.0, "g": 9.80665, "mg": 9.80665e-3}
_MAG = {"ut": 1.0, "µt": 1.0, "nt": 1e-3, "mt": 1e3, "t": 1e6, "g": 100.0, "gauss": 100.0,
        "mg": 0.1, "mgauss": 0.1}
_COLS = ("t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")
_GROUP = {"t": "t", "gx": "gyr", "gy": "gyr", "gz": "gyr", "ax": "acc", "ay": "acc", "az": "acc",
          "mx": "mag", "my": "mag", "mz": "mag"}
_TABLE = {"t": _TIME, "gyr": _GYR, "acc": _ACC, "mag": _MAG}
_BRACKET = re.compile(r"^\s*([A-Za-z]+)\s*[\[(]\s*([^\])]+?)\s*[\])]\s*$")


def _unit_factor(group: str, unit: str) -> float:
    table = _TABLE[group]
    key = unit.strip().replace(" ", "")
    if group == "mag":
        key = key.lower()
    if key not in table:
        raise ValueError(f"line protocol header: unknown {group} unit {unit!r}; known: {', '.join(table)}")
    return table[key]


@dataclass(frozen=True)
class LineSample:
    t: float  # s (device clock)
    gyr: np.ndarray  # rad/s
    acc: np.ndarray  # m/s²
    mag: np.ndarray | None  # µT
    session: int
    host_t: float = math.nan


@dataclass
class LineStats:
    lines: int = 0
    samples: int = 0
    rejected: int = 0
    duplicates: int = 0
    headers: int = 0
    sessions: int = 1

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class LineParser:
    max_line: int = 512
    max_dt_s: float = 1.0
    stats: LineStats = field(default_factory=LineStats)

    def __post_init__(self) -> None:
        self._buf = bytearray()
        self.factors = {"t": 1.0, "gyr": 1.0, "acc": 1.0, "mag": 1.0}
        self._have_header = False
        self._warned = False
        self._last_t: float | None = None
        self._pending: LineSample | None = None
        self.session = 1

    def set_units(self, **units: str) -> None:
        """``set_units(t="ms", gyr="deg/s", acc="g", mag="uT")`` (any subset)."""
        for group, unit in units.items():
            self.factors[group] = _unit_factor(group, unit)
        self._have_header = True

    def _header(self, text: str) -> bool:
        body = text.lstrip("#").strip()
        if body.lower().startswith("units:"):
            pairs = body[6:].split()
            units = {}
            for pair in pairs:
                k, sep, v = pair.partition("=")
                if not sep or k not in _TABLE:
                    raise ValueError(f"line protocol units line: bad item {pair!r} (t=, gyr=, acc=, mag=)")
                units[k] = v
            self.set_units(**units)
            return True
        parts = [p.strip() for p in body.split(",")]
        names = []
        units = {}
        for p in parts:
            m = _BRACKET.match(p)
            name = (m.group(1) if m else p).lower()
            if name not in _COLS:
                return False
            names.append(name)
            if m:
                g = _GROUP[name]
                f = _unit_factor(g, m.group(2))
                if g in units and units[g] != f:
                    raise ValueError(f"line protocol header: mixed units within {g}")
                units[g] = f
        if tuple(names) not in (_COLS, _COLS[:7]):
            raise ValueError(f"line protocol header: expected columns {','.join(_COLS)} (mag optional), "
                             f"got {','.join(names)}")
        self.factors.update(units)
        self._have_header = True
        return True

    def _line(self, raw: bytes, host_t: float) -> LineSample | None:
        self.stats.lines += 1
        text = raw.decode("utf-8", "replace").strip()
        if not text:
            return None
        first = text.lstrip("#").lstrip()[:1]
        if text.startswith("#") or first.isalpha():
            try:
                if self._header(text):
                    self.stats.headers += 1
                    return None
            except ValueError as exc:
                log.warning("%s", exc)
            if not text.startswith("#"):
                self.stats.rejected += 1
            return None
        parts = text.replace(";", ",").replace("\t", ",").split(",")
        if len(parts) not in (7, 10):
            self.stats.rejected += 1
            return None
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            self.stats.rejected += 1
            return None
        if not np.all(np.isfinite(v)):
            self.stats.rejected += 1
            return None
        if not self._have_header and not self._warned:
            self._warned = True
            log.warning("line protocol: no unit header; taking s, rad/s, m/s², µT")
        f = self.factors
        t = float(v[0] * f["t"])
        smp = LineSample(t, v[1:4] * f["gyr"], v[4:7] * f["acc"],
                         v[7:10] * f["mag"] if len(v) == 10 else None, self.session, host_t)
        return self._chain(smp)

    def _continues(self, t_prev: float, t: float) -> bool:
        return 0.0 < t - t_prev <= self.max_dt_s

    def _chain(self, smp: LineSample) -> LineSample | list[LineSample] | None:
        """Garbage before a line becomes part of its first field (``"-" + "3.2"``, ``"7" + "0.02"``),
        so a time stamp that does not continue the last one (0 < Δt ≤ ``max_dt_s``) is held
        until the next line continues *it* (a restart or a real pause), else discarded."""
        t = smp.t
        pend = self._pending
        if (self._last_t is not None and t == self._last_t) or (pend is not None and t == pend.t):
            self.stats.duplicates += 1
            return None
        if self._last_t is not None and self._continues(self._last_t, t):
            self._pending = None
            return self._accept(smp)
        if pend is not None and self._continues(pend.t, t):
            self._pending = None
            if self._last_t is not None and pend.t < self._last_t:
                self.session += 1
                self.stats.sessions += 1
                log.info("line protocol: time went back (%.6g -> %.6g s): new session %d",
                         self._last_t, pend.t, self.session)
            a = self._accept(LineSample(pend.t, pend.gyr, pend.acc, pend.mag, self.session, pend.host_t))
            b = self._accept(LineSample(smp.t, smp.gyr, smp.acc, smp.mag, self.session, smp.host_t))
            return [a, b]
        if pend is not None:
            self.stats.rejected += 1  # the held line was not confirmed
        self._pending = smp
        return None

    def _accept(self, smp: LineSample) -> LineSample:
        self._last_t = smp.t
        self.stats.samples += 1
        return smp

    def feed(self, data: bytes, host_t: float = math.nan) -> list[LineSample]:
        self._buf.extend(data)
        out = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > self.max_line:  # no newline in sight: garbage
                    self.stats.rejected += 1
                    self._buf.clear()
                break
            raw = bytes(self._buf[:i])
            del self._buf[:i + 1]
            if len(raw) > self.max_line:
                self.stats.rejected += 1
                continue
            s = self._line(raw.replace(b"\r", b""), host_t)
            if isinstance(s, list):
                out.extend(s)
            elif s is not None:
                out.append(s)
        return out


def format_header(mag: bool = True) -> str:
    cols = "t[s],gx[rad/s],gy[rad/s],gz[rad/s],ax[m/s2],ay[m/s2],az[m/s2]"
    return cols + (",mx[uT],my[uT],mz[uT]" if mag else "")


def format_line(t: float, gyr, acc, mag=None) -> str:
    vals = [t, *gyr, *acc] + (list(mag) if mag is not None else [])
    return ",".join(repr(float(x)) for x in vals)
