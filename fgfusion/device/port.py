"""Serial ports for the recorder: a plain POSIX tty (no input flush on open) or pyserial.

pyserial's ``open()`` discards bytes already waiting in the input queue; after a reopen that can
lose samples the board sent while the port was closed. On POSIX, a path that is a character
device (``/dev/ttyACM0``, a pty, or a symlink to one) is therefore opened directly, in raw mode;
anything else (``COM3`` on Windows, pyserial URLs such as ``loop://``) goes through pyserial.
"""

from __future__ import annotations

import errno
import os
import select
import stat
import time


class PortGone(OSError):
    """The device disappeared (unplugged, or the pty closed)."""


class PosixTty:
    def __init__(self, path: str):
        self.path = path
        try:
            self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise PortGone(exc.errno, f"cannot open {path}: {exc.strerror}") from None
        try:
            import termios
            import tty
            tty.setraw(self.fd, termios.TCSANOW)
        except Exception:  # not a tty (e.g. a FIFO in tests): leave it as it is
            pass

    def read(self, n: int = 4096, timeout: float = 0.1) -> bytes:
        try:
            r, _, _ = select.select([self.fd], [], [], timeout)
            if not r:
                return b""
            data = os.read(self.fd, n)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise PortGone(exc.errno, f"{self.path}: {exc.strerror}") from None
        if not data:
            raise PortGone(errno.EIO, f"{self.path}: end of file (device gone)")
        return data

    def write(self, data: bytes, timeout: float = 1.0) -> None:
        view, deadline = memoryview(data), time.monotonic() + timeout
        while view:
            try:
                view = view[os.write(self.fd, view):]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise PortGone(errno.ETIMEDOUT, f"{self.path}: write timed out") from None
                select.select([], [self.fd], [], 0.01)
            except OSError as exc:
                raise PortGone(exc.errno, f"{self.path}: {exc.strerror}") from None

    def close(self) -> None:
        if self.fd >= 0:
            try:
                os.close(self.fd)
            finally:
                self.fd = -1


class PySerialPort:
    def __init__(self, url: str, baudrate: int = 115200):
        try:
            import serial
        except ImportError:
            raise RuntimeError("this port needs pyserial: pip install 'fgfusion[device]'") from None
        self._serial_mod = serial
        try:
            self.s = serial.serial_for_url(url, baudrate=baudrate, timeout=0)
        except (serial.SerialException, OSError) as exc:
            raise PortGone(errno.ENODEV, f"cannot open {url}: {exc}") from None
        self.path = url

    def read(self, n: int = 4096, timeout: float = 0.1) -> bytes:
        try:
            self.s.timeout = timeout
            first = self.s.read(1)
            if not first:
                return b""
            self.s.timeout = 0
            return first + self.s.read(max(0, min(n - 1, self.s.in_waiting)))
        except (self._serial_mod.SerialException, OSError) as exc:
            raise PortGone(errno.EIO, f"{self.path}: {exc}") from None

    def write(self, data: bytes, timeout: float = 1.0) -> None:
        try:
            self.s.write_timeout = timeout
            self.s.write(data)
        except (self._serial_mod.SerialException, OSError) as exc:
            raise PortGone(errno.EIO, f"{self.path}: {exc}") from None

    def close(self) -> None:
        try:
            self.s.close()
        except Exception:
            pass


def open_port(path: str):
    """Open ``path`` (see the module docstring for which implementation is used)."""
    if os.name == "posix" and "://" not in path:
        try:
            if stat.S_ISCHR(os.stat(path).st_mode):
                return PosixTty(path)
        except FileNotFoundError:
            raise PortGone(errno.ENOENT, f"{path}: no such device (unplugged?)") from None
    return PySerialPort(path)
