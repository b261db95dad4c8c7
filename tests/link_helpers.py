"""Shared helpers of the link tests: raw peers (the far end of a real PTY / socket, without a Link),
a frame packer acting as firmware, and fd/thread accounting."""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty

from armbridge.drivers import armlink
from armbridge.drivers.link import Link, open_link
from armbridge.drivers.signing import signing_timestamp_now


def open_fds() -> set[int]:
    return {int(n) for n in os.listdir("/proc/self/fd")}


def live_threads() -> set[threading.Thread]:
    return set(threading.enumerate())


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now (bound, read, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_pty() -> tuple[int, str]:
    """A PTY pair in raw mode: (master fd, slave path); the slave fd itself is closed again."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


class Packer:
    """Packs messages as a firmware component would (its own seq, optional signing)."""

    def __init__(self, sysid: int = 1, compid: int = 1, key: bytes | None = None, link_id: int = 0):
        self.mav = armlink.MAVLink(None, sysid, compid)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing_timestamp_now()

    def pack(self, msg: armlink.MAVLink_message) -> bytes:
        raw = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return raw


class RawPeer:
    """The far end of a transport, as plain bytes."""

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def fileno(self) -> int:
        raise NotImplementedError

    def _read_some(self) -> bytes:
        raise NotImplementedError

    def read_until(self, n: int, timeout: float = 5.0) -> bytes:
        """Read until at least n bytes arrived (or timeout); returns what arrived."""
        out = bytearray()
        deadline = time.monotonic() + timeout
        while len(out) < n and (left := deadline - time.monotonic()) > 0:
            if select.select([self.fileno()], [], [], left)[0]:
                out += self._read_some()
        return bytes(out)

    def close(self) -> None:
        raise NotImplementedError


class FdPeer(RawPeer):
    def __init__(self, fd: int):
        self.fd = fd

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]

    def fileno(self) -> int:
        return self.fd

    def _read_some(self) -> bytes:
        try:
            return os.read(self.fd, 65536)
        except OSError:
            return b""

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class SockPeer(RawPeer):
    def __init__(self, sock: socket.socket, dest=None):
        self.sock, self.dest = sock, dest

    def write(self, data: bytes) -> None:
        if self.dest is None:
            self.sock.sendall(data)
        else:
            self.sock.sendto(data, self.dest)

    def fileno(self) -> int:
        return self.sock.fileno()

    def _read_some(self) -> bytes:
        return self.sock.recv(65536)

    def close(self) -> None:
        self.sock.close()


TRANSPORTS = ("pty", "udp", "tcp", "loop")


def make_transport(kind: str, **link_kwargs) -> tuple[Link, RawPeer]:
    """An open link of the given kind and the raw far end of its transport."""
    link_kwargs.setdefault("heartbeat", False)
    if kind == "pty":
        master, path = open_pty()
        link = open_link(path, **link_kwargs).open()
        return link, FdPeer(master)
    if kind == "udp":
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind(("127.0.0.1", 0))
        link = open_link(f"udp://127.0.0.1:{peer.getsockname()[1]}", **link_kwargs).open()
        return link, SockPeer(peer, ("127.0.0.1", link.address[1]))
    if kind == "tcp":
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        try:
            link = open_link(f"tcp://127.0.0.1:{srv.getsockname()[1]}", **link_kwargs).open()
            conn, _ = srv.accept()
        finally:
            srv.close()
        return link, SockPeer(conn)
    if kind == "loop":
        from armbridge.drivers.transports import loop
        name = f"conformance-{time.monotonic_ns()}"
        link = open_link(f"loop://{name}", **link_kwargs).open()
        with loop._registry_lock:
            other = loop._registry.pop(name)
        link._waiting_end = None  # the test owns the other end now
        return link, SockPeer(other)
    raise ValueError(kind)


def recv_n(link: Link, n: int, timeout: float = 5.0) -> list:
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n and (left := deadline - time.monotonic()) > 0:
        rx = link.recv(timeout=left)
        if rx is not None:
            out.append(rx)
    return out


def drain_until_bytes(link: Link, bytes_in: int, timeout: float = 5.0) -> list:
    """recv() until the link has read `bytes_in` bytes in total; returns the frames received meanwhile."""
    out = []
    deadline = time.monotonic() + timeout
    while link.stats.bytes_in < bytes_in and time.monotonic() < deadline:
        rx = link.recv(timeout=0.01)
        if rx is not None:
            out.append(rx)
    while (rx := link.recv(timeout=0)) is not None:
        out.append(rx)
    return out
