"""File-descriptor link: an already open descriptor, e.g. the master side of a PTY pair.

URL grammar:

    fd://N            (N: an open, readable and writable file descriptor; the link takes ownership)

Used by `armbridge selftest`, the tests and the benchmark to put a link on the master end of a PTY
whose slave end another link opens by path. The link closes the descriptor on close(). It cannot be
reopened: EIO or EOF (the other end closed) is a final link-down event.
"""

from __future__ import annotations

import logging
import os
import select

from armbridge.drivers.link import Link, LinkInitializationError, _TransportLost

WRITE_TIMEOUT_S = 0.1   # how long send() may block on a full output buffer before dropping the frame


def write_all(fd: int, data: bytes, timeout_s: float) -> int:
    """Write `data` to a non-blocking descriptor, waiting up to `timeout_s` each time it is full.
    Returns the bytes written: len(data), or fewer when the reader stopped draining (shared with serial)."""
    view = memoryview(data)
    while view:
        try:
            n = os.write(fd, view)
        except BlockingIOError:
            if not select.select([], [fd], [], timeout_s)[1]:
                break
            continue
        view = view[n:]
    return len(data) - len(view)


class FdLink(Link):
    reconnectable = False

    def __init__(self, url: str, **kwargs) -> None:
        super().__init__(url, **kwargs)
        try:
            self._owned_fd: int | None = int(self._parsed.netloc)
        except ValueError as err:
            raise LinkInitializationError(f"link URL {url!r}: expected fd://N") from err
        self._fd: int | None = None

    def _open_transport(self) -> None:
        if self._owned_fd is None:
            raise LinkInitializationError(f"{self.name}: descriptor already closed; an fd link cannot reopen")
        os.fstat(self._owned_fd)  # OSError (EBADF) if it is not open
        os.set_blocking(self._owned_fd, False)
        self._fd = self._owned_fd

    def _close_transport(self) -> None:
        fd, self._fd, self._owned_fd = self._fd if self._fd is not None else self._owned_fd, None, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def _fileno(self) -> int | None:
        return self._fd

    def _read(self) -> bytes:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return b""
        if not data:
            raise _TransportLost("EOF")
        return data

    def _write(self, data: bytes) -> bool:
        written = write_all(self._fd, data, WRITE_TIMEOUT_S)
        if written < len(data):
            self._ratelog(logging.WARNING, "fd-tx", "%s: peer not reading, frame dropped", self.name)
            return False
        return True
