"""TCP link: a client that reconnects, or a server that serves one client at a time.

URL grammar:

    tcp://HOST:PORT              connect to HOST:PORT (open() fails if nobody listens; after that a
                                 dropped connection is a link-down event and recv() reconnects with backoff)
    tcp://HOST:PORT?listen=1     listen on HOST:PORT (PORT 0 picks a free one: see `link.address`) and
                                 serve one client; when it leaves (link-down event) the next one is accepted
                                 (a reconnect). Until a client is there, frames are counted as tx_dropped.
                                 A client that has sent no accepted frame for GIVE_WAY_S gives its place to
                                 a client waiting to connect (a link-down event, then a reconnect).

    tcp://127.0.0.1:5760
    tcp://0.0.0.0:5760?listen=1

TCP_NODELAY is set: a 60-byte set-point must not wait for Nagle's algorithm.

Why a silent client gives way: anyone who can reach the port can connect first and say nothing, and the
one client slot would be theirs until they leave; the real peer (a ground station sending STOP, a
transducer) would wait in the accept queue with its frames unread. An accepted frame passes the CRC and,
when the link requires signing, the signature: on a signed link only a keyed peer keeps the slot. On an
unsigned one a stranger who speaks MAVLink still can, which is one more reason to sign.
"""

from __future__ import annotations

import logging
import select
import socket
import time

from armbridge.drivers.link import Link, LinkInitializationError, _TransportLost, host_port

logger = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 2.0
RECONNECT_TIMEOUT_S = 0.2   # a reconnect attempt happens inside recv(): keep it short
WRITE_TIMEOUT_S = 1.0
GIVE_WAY_S = 2.0            # server: a client silent this long gives its place to one waiting to connect


class TcpLink(Link):
    url_options = {"listen"}

    def __init__(self, url: str, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self.host, self.port = host_port(url, self._parsed.netloc)
        self.listen = self._parsed.flag("listen")
        self._server: socket.socket | None = None
        self._sock: socket.socket | None = None
        self._ever_connected = False
        self._client_heard = 0.0            # monotonic s: the client's last accepted frame, or its connect
        self.address: tuple | None = None   # server: the bound (host, port); client: the local end

    def _open_transport(self) -> None:
        if self.listen:
            self._open_server()
        else:
            self._connect(RECONNECT_TIMEOUT_S if self._ever_connected else CONNECT_TIMEOUT_S)

    def _open_server(self) -> None:
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)
            family, _, _, _, addr = infos[0]
        except socket.gaierror as err:
            raise LinkInitializationError(f"{self.name}: cannot resolve {self.host!r}: {err}") from err
        srv = socket.socket(family, socket.SOCK_STREAM)
        try:
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind(addr)
            srv.listen(1)
            srv.setblocking(False)
        except OSError as err:
            srv.close()
            raise LinkInitializationError(f"{self.name}: cannot listen: {err.strerror or err}") from err
        self._server = srv
        self.address = srv.getsockname()[:2]

    def _connect(self, timeout: float) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=timeout)
        except OSError as err:
            raise LinkInitializationError(f"{self.name}: cannot connect to {self.host}:{self.port}: "
                                          f"{err.strerror or err}") from err
        self._adopt(sock)
        self.address = sock.getsockname()[:2]
        self._ever_connected = True

    def _adopt(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(WRITE_TIMEOUT_S)  # reads only happen after select(); this bounds sendall()
        self._sock = sock
        self._client_heard = time.monotonic()   # a new client has GIVE_WAY_S to speak

    def _heard_from(self, mono: float) -> None:
        self._client_heard = mono

    def _health(self) -> str | None:
        """Server: a client silent for GIVE_WAY_S while another waits to connect is replaced by it. Not a
        failure of the link (None): the slot changes hands, counted as a link-down and a reconnect."""
        if not self.listen or self._sock is None or self._server is None:
            return None
        silent_s = time.monotonic() - self._client_heard
        if silent_s < GIVE_WAY_S or not select.select([self._server], [], [], 0)[0]:
            return None
        try:
            sock, addr = self._server.accept()
        except (BlockingIOError, ConnectionAbortedError):
            return None
        try:
            old = self._sock.getpeername()
        except OSError:
            old = "?"
        self._client_gone(f"client {old} sent no frame for {silent_s:.1f} s and a client is waiting")
        self._adopt(sock)
        self._note_reconnect(f"client {addr}, in place of the silent one")
        return None

    def _close_client(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _close_transport(self) -> None:
        self._close_client()
        srv, self._server = self._server, None
        if srv is not None:
            srv.close()

    def _fileno(self) -> int | None:
        if self._sock is not None:
            return self._sock.fileno()
        return self._server.fileno() if self._server is not None else None

    def _read(self) -> bytes:
        if self._sock is None:  # server, no client: the listening socket is readable
            try:
                sock, addr = self._server.accept()
            except (BlockingIOError, ConnectionAbortedError):
                return b""
            self._adopt(sock)
            if self._ever_connected:
                self._note_reconnect(f"client {addr}")
            else:
                logger.info("%s: client %s connected", self.name, addr)
            self._ever_connected = True
            return b""
        try:
            data = self._sock.recv(65536)
        except (BlockingIOError, socket.timeout):
            return b""
        except OSError as err:
            if self.listen:
                self._client_gone(str(err))
                return b""
            raise
        if not data:
            if self.listen:
                self._client_gone("client closed the connection")
                return b""
            raise _TransportLost("server closed the connection")
        return data

    def _client_gone(self, reason: str) -> None:
        self._close_client()
        self._note_down(reason)

    def _write(self, data: bytes) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendall(data)
        except OSError as err:
            if self.listen:
                self._client_gone(f"send failed: {err}")
                return False
            raise
        return True
