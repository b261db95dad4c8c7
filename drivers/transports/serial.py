"""Serial link: a UART, a USB serial adapter, or a PTY (what the simulator announces).

URL grammar:

    serial://PATH[?baud=N][&by_id=STABLE_PATH][&low_latency=0|1]
    PATH                                   (a bare device path: /dev/pts/5, /tmp/arm0 -> /dev/pts/5)

    serial:///dev/ttyUSB0?baud=921600
    serial:///dev/ttyUSB0?baud=921600&by_id=/dev/serial/by-id/usb-FTDI_FT232R_A50285BI-if00-port0
    /dev/pts/5

baud defaults to 921600 (a PTY ignores it). by_id names a stable path for the same device (udev's
/dev/serial/by-id/...): it is tried first on every (re)open, so a replugged adapter that comes back as
ttyUSB1 is still found. low_latency=1 (default) asks the kernel for low-latency mode: the
ASYNC_LOW_LATENCY serial flag (pyserial's set_low_latency_mode) and, for FTDI adapters, a 1 ms
latency_timer in sysfs (the 16 ms default would add up to 16 ms to every frame). A PTY supports neither;
the link logs that once at INFO and exposes `link.low_latency` (False) and `link.low_latency_reason`.

Replug: EIO, EOF or the path vanishing is a link-down event; recv() then reopens the path (by_id first)
with backoff until the device is back.
"""

from __future__ import annotations

import logging
import os

import serial as pyserial

from armbridge.drivers.link import Link, LinkInitializationError, _TransportLost
from armbridge.drivers.transports.fd import write_all

logger = logging.getLogger(__name__)

DEFAULT_BAUD = 921600
WRITE_TIMEOUT_S = 0.1   # how long send() may block on a full output buffer before dropping the frame


class SerialLink(Link):
    url_options = {"baud", "by_id", "low_latency"}

    def __init__(self, url: str, **kwargs) -> None:
        super().__init__(url, **kwargs)
        p = self._parsed
        self.path = p.path
        if p.netloc:
            raise LinkInitializationError(f"link URL {url!r}: a serial URL has three slashes and an absolute "
                                          f"path: serial:///{p.netloc}{p.path}")
        if not self.path:
            raise LinkInitializationError(f"link URL {url!r}: no device path (serial:///dev/ttyUSB0)")
        self.baud = p.integer("baud", DEFAULT_BAUD)
        if self.baud <= 0:
            raise LinkInitializationError(f"link URL {url!r}: baud must be positive")
        self.by_id = p.query.get("by_id") or None
        self._want_low_latency = p.flag("low_latency", True)
        self._ser: pyserial.Serial | None = None
        self._fd: int | None = None
        self.device_path: str | None = None   # the path actually opened
        self._low_latency_logged = False
        self.low_latency = False
        self.low_latency_reason = "not opened yet"

    def _candidates(self) -> list[str]:
        return [p for p in (self.by_id, self.path) if p]

    def _open_transport(self) -> None:
        errors = []
        for path in self._candidates():
            try:
                ser = pyserial.Serial(port=path, baudrate=self.baud, timeout=0, write_timeout=WRITE_TIMEOUT_S)
            except (pyserial.SerialException, OSError, ValueError) as err:
                errors.append(f"{path}: {err}")
                continue
            self._ser, self._fd, self.device_path = ser, ser.fileno(), path
            os.set_blocking(self._fd, False)
            self._set_low_latency()
            return
        raise LinkInitializationError(f"{self.name}: cannot open serial device ({'; '.join(errors)})")

    def _set_low_latency(self) -> None:
        if not self._want_low_latency:
            self.low_latency, self.low_latency_reason = False, "disabled by URL (low_latency=0)"
        else:
            done, why = [], []
            try:
                self._ser.set_low_latency_mode(True)
                done.append("ASYNC_LOW_LATENCY")
            except (ValueError, OSError, NotImplementedError, AttributeError) as err:
                why.append(f"ASYNC_LOW_LATENCY not supported ({err})")
            timer = _ftdi_latency_timer(self.device_path)
            if timer is None:
                why.append("no sysfs latency_timer (not an FTDI USB adapter)")
            else:
                try:
                    with open(timer, "w") as f:
                        f.write("1")
                    done.append("FTDI latency_timer=1 ms")
                except OSError as err:
                    why.append(f"cannot write {timer} ({err.strerror}; needs write permission)")
            self.low_latency = bool(done)
            self.low_latency_reason = "; ".join(done + why)
        if not self._low_latency_logged:
            self._low_latency_logged = True
            logger.info("%s: low latency %s: %s", self.name, "on" if self.low_latency else "off",
                        self.low_latency_reason)

    def _close_transport(self) -> None:
        ser, self._ser, self._fd = self._ser, None, None
        if ser is not None:
            try:
                ser.close()
            except Exception as err:  # closing a vanished device may fail; the fd is released anyway
                logger.debug("%s: close: %s", self.name, err)

    def _fileno(self) -> int | None:
        return self._fd

    def _read(self) -> bytes:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return b""
        if not data:
            raise _TransportLost("device returned EOF (hung up)")
        return data

    def _write(self, data: bytes) -> bool:
        written = write_all(self._fd, data, WRITE_TIMEOUT_S)
        if written < len(data):
            # The device is not draining (flow control, a stalled peer): drop this frame, do not call the
            # link down; an unplug shows up as EIO instead.
            self._ratelog(logging.WARNING, "serial-tx", "%s: output buffer full for %.1f s, frame dropped%s",
                          self.name, WRITE_TIMEOUT_S, " (partly written)" if written else "")
            return False
        return True

    def _health(self) -> str | None:
        if self.device_path and not os.path.exists(self.device_path):
            return f"device path {self.device_path} vanished"
        return None


def _ftdi_latency_timer(path: str | None) -> str | None:
    if not path:
        return None
    name = os.path.basename(os.path.realpath(path))
    timer = f"/sys/bus/usb-serial/devices/{name}/latency_timer"
    return timer if os.path.exists(timer) else None
