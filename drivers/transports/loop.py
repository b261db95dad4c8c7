"""In-process loop link: two links in one process joined by a socket pair, for tests.

URL grammar:

    loop://NAME      the first link opened with NAME gets one end of a fresh pair, the second gets the
                     other end; a third open of the same NAME starts a new pair

    loop://sim       (e.g. the simulator's side and the daemon's side in one test process)

When one end closes, the other sees a final link-down event (a loop link does not reopen). The pair is
a Unix stream socket pair, so select(), partial reads and fd accounting are those of a real transport.
"""

from __future__ import annotations

import logging
import socket
import threading

from armbridge.drivers.link import Link, LinkInitializationError, _TransportLost

_registry: dict[str, socket.socket] = {}
_registry_lock = threading.Lock()


class LoopLink(Link):
    reconnectable = False

    def __init__(self, url: str, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self.loop_name = self._parsed.netloc + self._parsed.path
        if not self.loop_name:
            raise LinkInitializationError(f"link URL {url!r}: expected loop://NAME")
        self._sock: socket.socket | None = None
        self._waiting_end: socket.socket | None = None  # our partner's end, until a partner takes it

    def _open_transport(self) -> None:
        with _registry_lock:
            other = _registry.pop(self.loop_name, None)
            if other is not None:
                self._sock = other
            else:
                a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
                self._sock, self._waiting_end = a, b
                _registry[self.loop_name] = b
        self._sock.settimeout(1.0)  # reads only follow select(); this bounds sendall()

    def _close_transport(self) -> None:
        with _registry_lock:
            if self._waiting_end is not None and _registry.get(self.loop_name) is self._waiting_end:
                del _registry[self.loop_name]  # nobody took our partner's end: it is ours to close
                self._waiting_end.close()
            self._waiting_end = None
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _fileno(self) -> int | None:
        return self._sock.fileno() if self._sock is not None else None

    def _read(self) -> bytes:
        try:
            data = self._sock.recv(65536)
        except (BlockingIOError, socket.timeout):
            return b""
        if not data:
            raise _TransportLost("the other end of the loop closed")
        return data

    def _write(self, data: bytes) -> bool:
        try:
            self._sock.sendall(data)
        except socket.timeout:
            # The other end has not read for a second: drop the frame rather than end the loop for good.
            self._ratelog(logging.WARNING, "loop-tx", "%s: other end not reading, frame dropped", self.name)
            return False
        return True
