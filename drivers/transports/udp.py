"""UDP link: datagrams to a fixed address, or a bound socket that answers the peers it heard.

URL grammar:

    udp://HOST:PORT              send to HOST:PORT from an ephemeral local port; replies come back on it
                                 (the socket is connected: datagrams from any other address are not delivered)
    udp://HOST:PORT?listen=1     bind HOST:PORT (PORT 0 picks a free one: see `link.address`) and send
                                 to every address a frame was accepted from in the last 10 s (at most
                                 8, the most recent): two ground stations each get their replies.
                                 Junk, or a frame that fails its signature, makes nobody a peer.
                                 Nothing is sent, and frames are counted as tx_dropped, until a peer
                                 has spoken

    udp://127.0.0.1:14550
    udp://0.0.0.0:14550?listen=1

UDP has no connection, so this link never goes down; `is_up()` (a peer's HEARTBEAT is recent) is what
tells whether anyone is there. Frames may be split or joined across datagrams: the decoder is a stream.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import struct
import time

from armbridge.drivers.link import Link, LinkInitializationError, host_port

logger = logging.getLogger(__name__)

LISTENER_TTL_S = 10.0   # listen: a peer not heard for this long is no longer answered
MAX_LISTENERS = 8

SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # <asm-generic/socket.h>; Python does not name it
_CMSG_SPACE = socket.CMSG_SPACE(4)


class UdpLink(Link):
    url_options = {"listen"}

    def __init__(self, url: str, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self.host, self.port = host_port(url, self._parsed.netloc)
        self.listen = self._parsed.flag("listen")
        self._sock: socket.socket | None = None
        self._remote: tuple | None = None   # client: the peer; listen: the newest peer (None: nobody yet)
        self._sender: tuple | None = None   # the address of the datagram being decoded
        self._listeners: dict[tuple, float] = {}   # listen: peer address -> time.monotonic() last heard
        self.address: tuple | None = None  # the local (host, port) once open
        # datagrams the kernel dropped because the receive buffer was full (SO_RXQ_OVFL; 0 where the OS
        # does not count them): whatever they held, a disarm among it, never reached the daemon
        self.os_drops = 0

    def _open_transport(self) -> None:
        self.os_drops = 0
        self._listeners = {}
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as err:
            raise LinkInitializationError(f"{self.name}: cannot resolve {self.host!r}: {err}") from err
        family, _, _, _, addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            if self.listen:
                # no SO_REUSEADDR: with it a second process (another daemon, any user) could bind the
                # same port and take the datagrams meant for this one, an operator's disarm among them
                sock.bind(addr)
                self._remote = None
            else:
                # connected: the kernel delivers only the peer's datagrams, so another local process
                # cannot inject frames from its own port (a forged button press on an unsigned link)
                sock.bind(("::" if family == socket.AF_INET6 else "0.0.0.0", 0))
                sock.connect(addr)
                self._remote = addr
            # the kernel counts the datagrams it drops for a full buffer (SO_RXQ_OVFL): `os_drops`
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            sock.setblocking(False)
        except OSError as err:
            sock.close()
            raise LinkInitializationError(f"{self.name}: cannot bind: {err.strerror or err}") from err
        self._sock = sock
        self.address = sock.getsockname()[:2]

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _fileno(self) -> int | None:
        return self._sock.fileno() if self._sock is not None else None

    def _read(self) -> bytes:
        try:
            data, anc, _flags, addr = self._sock.recvmsg(65535, _CMSG_SPACE)
        except BlockingIOError:
            return b""
        except OSError as err:  # e.g. ICMP errors surfacing; UDP has no connection to lose
            self._ratelog(logging.WARNING, "udp-rx", "%s: receive error: %s", self.name, err)
            return b""
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                dropped = struct.unpack("=I", value[:4])[0]   # since the socket was made
                if dropped > self.os_drops:
                    self._ratelog(logging.WARNING, "udp-drop", "%s: the OS dropped %d datagram(s) for a full "
                                  "receive buffer (a flood?)", self.name, dropped - self.os_drops)
                    self.os_drops = dropped
        self._sender = addr
        return data

    def _heard_from(self, mono: float) -> None:
        if not self.listen or self._sender is None:
            return
        addr = self._sender
        if addr not in self._listeners:
            logger.info("%s: replying to %s", self.name, addr)
            self._next_heartbeat = 0.0  # introduce ourselves to the new peer at once
            if len(self._listeners) >= MAX_LISTENERS:   # the one heard longest ago makes room
                del self._listeners[min(self._listeners, key=self._listeners.get)]
        self._listeners[addr] = mono
        self._remote = addr

    def _write(self, data: bytes) -> bool:
        if self._remote is None:
            return False
        if not self.listen:
            try:
                self._sock.send(data)
            except OSError as err:
                self._ratelog(logging.WARNING, "udp-tx", "%s: send error: %s", self.name, err)
                return False
            return True
        horizon = time.monotonic() - LISTENER_TTL_S
        peers = [a for a, t in self._listeners.items() if t >= horizon] or [self._remote]
        sent = False
        for addr in peers:
            try:
                self._sock.sendto(data, addr)
                sent = True
            except OSError as err:
                self._ratelog(logging.WARNING, "udp-tx", "%s: send error to %s: %s", self.name, addr, err)
        return sent
