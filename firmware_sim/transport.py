"""The simulator's own byte transports (PTY, UDP, TCP) and the paced-UART token bucket.

Deliberately independent of armbridge.drivers.link: the host and the simulator must not share transport code.

Grammar (what `make_transport` takes):
  pty                      a fresh PTY pair; the slave path is the device (`device: /dev/pts/N`)
  pty + link_path=PATH     the same, plus a stable symlink PATH -> slave, re-created on every reconnect
  udp + port=N             bind 127.0.0.1:N (0 = ephemeral); replies go to the last sender
  tcp + port=N             listen on 127.0.0.1:N; one client at a time, back to listening when it leaves

All fds are non-blocking. `read()` returns b"" when nothing is there; `write()` returns how many bytes
the OS took (a full PTY buffer takes fewer: the caller keeps the rest queued).
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import tty

log = logging.getLogger(__name__)


class TransportError(OSError):
    """A transport that cannot be opened (bad path, port in use)."""


class Transport:
    """Small abstract byte pipe. Back-ends implement the _open/_close hooks and the I/O."""

    device: str = ""

    def open(self) -> str:
        self._open()
        return self.device

    def close(self) -> None:
        self._close()

    def fds(self) -> list[int]:
        raise NotImplementedError

    def read(self, max_bytes: int) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes) -> int:
        raise NotImplementedError

    @property
    def peer_generation(self) -> int:
        """Bumped when a new peer may have appeared (reconnect, new TCP client): re-gate streaming."""
        return self._gen

    _gen = 0

    def _open(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


class PtyTransport(Transport):
    def __init__(self, link_path: str | None = None):
        self.link_path = link_path
        self.master: int | None = None
        self.slave: int | None = None
        self.slave_name = ""

    def _open(self) -> None:
        master, slave = os.openpty()
        # Raw on both ends: no echo, no line discipline, 8-bit clean.
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self.slave = master, slave  # keep the slave open: no EIO while no host is attached
        self.slave_name = os.ttyname(slave)
        self.device = self.slave_name
        if self.link_path:
            tmp = f"{self.link_path}.tmp{os.getpid()}"
            try:
                if os.path.lexists(tmp):
                    os.unlink(tmp)
                os.symlink(self.slave_name, tmp)
                os.replace(tmp, self.link_path)  # atomic: the path is never half there
            except OSError as err:
                self._close()
                raise TransportError(err.errno, f"cannot create link {self.link_path}: {err.strerror}") from err
            self.device = self.link_path
        self._gen += 1
        log.info("PTY %s%s", self.slave_name, f" (link {self.link_path})" if self.link_path else "")

    def _close(self) -> None:
        # The symlink goes first: by the time the host's fd fails, the path is already gone.
        if self.link_path:
            try:
                if os.path.islink(self.link_path):
                    os.unlink(self.link_path)
            except OSError as err:
                log.warning("cannot remove %s: %s", self.link_path, err)
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None

    def fds(self) -> list[int]:
        return [self.master] if self.master is not None else []

    def read(self, max_bytes: int) -> bytes:
        if self.master is None or max_bytes <= 0:
            return b""
        try:
            return os.read(self.master, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as err:
            if err.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> int:
        if self.master is None:
            return 0
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0
        except OSError as err:
            if err.errno in (errno.EIO, errno.EAGAIN):
                return 0
            raise


class UdpTransport(Transport):
    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.peer = None

    def _open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.host, self.port))
        except OSError as err:
            s.close()
            raise TransportError(err.errno, f"cannot bind udp {self.host}:{self.port}: {err.strerror}") from err
        s.setblocking(False)
        self.sock = s
        self.port = s.getsockname()[1]
        self.device = f"udp://{self.host}:{self.port}"
        self._gen += 1

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self.peer = None

    def fds(self) -> list[int]:
        return [self.sock.fileno()] if self.sock is not None else []

    def read(self, max_bytes: int) -> bytes:
        if self.sock is None or max_bytes <= 0:
            return b""
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        if addr != self.peer:
            self.peer = addr
            self._gen += 1
        return data  # datagrams are not split; pacing debits what was read

    def write(self, data: bytes) -> int:
        if self.sock is None or self.peer is None:
            return len(data)  # nobody to send to: the line is idle, bytes fall on the floor
        try:
            self.sock.sendto(data, self.peer)
        except (BlockingIOError, ConnectionRefusedError):
            return 0
        return len(data)


class TcpTransport(Transport):
    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        self.host, self.port = host, port
        self.lsock: socket.socket | None = None
        self.conn: socket.socket | None = None

    def _open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
            s.listen(1)
        except OSError as err:
            s.close()
            raise TransportError(err.errno, f"cannot listen on tcp {self.host}:{self.port}: {err.strerror}") from err
        s.setblocking(False)
        self.lsock = s
        self.port = s.getsockname()[1]
        self.device = f"tcp://{self.host}:{self.port}"

    def _close(self) -> None:
        for s in (self.conn, self.lsock):
            if s is not None:
                s.close()
        self.conn = self.lsock = None

    def fds(self) -> list[int]:
        return [s.fileno() for s in (self.lsock, self.conn) if s is not None]

    def _drop_client(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None
            log.info("tcp client left")

    def read(self, max_bytes: int) -> bytes:
        if self.lsock is not None and self.conn is None:
            try:
                conn, addr = self.lsock.accept()
            except BlockingIOError:
                return b""
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.conn = conn
            self._gen += 1
            log.info("tcp client %s:%d", *addr)
        if self.conn is None or max_bytes <= 0:
            return b""
        try:
            data = self.conn.recv(max_bytes)
        except BlockingIOError:
            return b""
        except OSError:
            self._drop_client()
            return b""
        if not data:
            self._drop_client()
        return data

    def write(self, data: bytes) -> int:
        if self.conn is None:
            return len(data)
        try:
            return self.conn.send(data)
        except BlockingIOError:
            return 0
        except OSError:
            self._drop_client()
            return len(data)


def make_transport(kind: str, link_path: str | None = None, port: int = 0, adapter=None) -> Transport:
    """`adapter`: a armbridge.firmware_sim.usb_serial.Adapter (or None) whose delivery shapes what the host reads."""
    if kind == "pty":
        t: Transport = PtyTransport(link_path)
    elif kind == "udp":
        t = UdpTransport(port)
    elif kind == "tcp":
        t = TcpTransport(port)
    else:
        raise ValueError(f"unknown transport {kind!r} (pty, udp, tcp)")
    return t if adapter is None else adapter.wrap(t)


class TokenBucket:
    """Bytes allowed on an 8N1 line: refills at baud/10 bytes/s up to `burst` bytes.

    The clock is passed in (seconds), so the same bucket paces in wall time (real-time mode) or in
    simulated time (lockstep). baud <= 0 means unpaced.
    """

    def __init__(self, baud: int, burst: float, t0: float = 0.0):
        self.rate = baud / 10.0 if baud > 0 else 0.0
        self.burst = float(burst)
        self.tokens = float(burst)
        self.t = t0

    @property
    def unpaced(self) -> bool:
        return self.rate <= 0.0

    def refill(self, now: float) -> float:
        if self.rate > 0.0 and now > self.t:
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = max(self.t, now)
        return self.tokens

    def available(self, now: float) -> int:
        return 1 << 30 if self.unpaced else int(self.refill(now))

    def take(self, n: int) -> None:
        if not self.unpaced:
            self.tokens -= n

    def wait_for(self, n: int, now: float) -> float:
        """Seconds until n bytes are available (0 if they are)."""
        if self.unpaced:
            return 0.0
        have = self.refill(now)
        return 0.0 if have >= n else (n - have) / self.rate
