"""systemd integration of the daemon: sd_notify(3) (READY, STATUS, STOPPING) and the service watchdog.

bridge/systemd/armbridge.service is the unit (Type=notify, WatchdogSec). No library is needed: a
notification is one datagram to $NOTIFY_SOCKET.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("armbridge.daemon")


class SdNotify:
    """sd_notify(3) without a dependency: a datagram to $NOTIFY_SOCKET when systemd gave us one."""

    def __init__(self):
        self.addr = os.environ.get("NOTIFY_SOCKET", "")
        if self.addr.startswith("@"):
            self.addr = "\0" + self.addr[1:]
        usec = os.environ.get("WATCHDOG_USEC", "")
        # ping at half the watchdog period, as sd_watchdog_enabled(3) advises
        self.watchdog_period_ns = int(usec) * 500 if usec.isdigit() and self.addr else 0
        self._next_watchdog_ns = 0
        self.sock = None
        if self.addr:
            try:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            except OSError as err:
                log.warning("sd_notify unavailable: %s", err)

    def send(self, *lines: str) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto("\n".join(lines).encode(), self.addr)
        except OSError as err:
            log.debug("sd_notify failed: %s", err)

    def watchdog(self, now_ns: int, status: str) -> None:
        """WATCHDOG=1 with the status, at most every half watchdog period: call it every loop turn, so a
        hung loop stops the pings and systemd restarts the service."""
        if self.watchdog_period_ns and now_ns >= self._next_watchdog_ns:
            self._next_watchdog_ns = now_ns + self.watchdog_period_ns
            self.send("WATCHDOG=1", f"STATUS={status}")
