"""armbridge.daemon.systemd (sd_notify over a real AF_UNIX datagram socket)."""

from __future__ import annotations

import os
import socket

import pytest

from armbridge.daemon.systemd import SdNotify


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.5)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield sock
    sock.close()


def _received(sock) -> list[str]:
    out = []
    sock.setblocking(False)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except BlockingIOError:
        return out


def test_notifications_reach_the_socket_systemd_names(notify_socket, monkeypatch):
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    n = SdNotify()
    n.send("READY=1", "STATUS=armbridge: DISCONNECTED")
    assert notify_socket.recv(4096) == b"READY=1\nSTATUS=armbridge: DISCONNECTED"
    n.watchdog(10**12, "ACTIVE")  # no WatchdogSec: no pings
    assert _received(notify_socket) == []


def test_the_watchdog_pings_at_half_its_period(notify_socket, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # WatchdogSec=2
    n = SdNotify()
    assert n.watchdog_period_ns == 1_000_000_000
    t0 = 5_000_000_000
    for dt_ms in (0, 1, 500, 999, 1000, 1500, 2000):  # one call per loop turn
        n.watchdog(t0 + dt_ms * 1_000_000, "DISARMED")
    assert _received(notify_socket) == ["WATCHDOG=1\nSTATUS=DISARMED"] * 3


def test_an_abstract_socket_address_is_used_as_such(monkeypatch):
    name = f"armbridge-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(0.5)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        SdNotify().send("STOPPING=1")
        assert sock.recv(4096) == b"STOPPING=1"
    finally:
        sock.close()


def test_without_systemd_nothing_is_sent_and_nothing_fails(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    n = SdNotify()
    assert n.sock is None and n.watchdog_period_ns == 0
    n.send("READY=1")
    n.watchdog(10**12, "ACTIVE")
