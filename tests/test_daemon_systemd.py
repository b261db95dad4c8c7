"""bridge.daemon.systemd (sd_notify over a real AF_UNIX datagram socket) and bridge.daemon.scheduling."""

from __future__ import annotations

import logging
import os
import socket
import threading

import pytest

from bridge.daemon import scheduling
from bridge.daemon.systemd import SdNotify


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


def test_realtime_switches_the_calling_thread_or_says_why_not(caplog):
    """SCHED_FIFO on the calling thread only (run in a thread of its own here, so the test process keeps
    its scheduling); without the privilege a warning naming the fix, never an exception."""
    seen = {}

    def control_thread():
        scheduling.realtime(0)
        seen["normal"] = os.sched_getscheduler(0)
        scheduling.realtime(10)
        seen["after"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)

    with caplog.at_level(logging.INFO, logger="armbridge.daemon"):
        t = threading.Thread(target=control_thread)
        t.start()
        t.join()
    assert seen["normal"] == os.SCHED_OTHER
    if seen["after"] == os.SCHED_FIFO:
        assert "control loop runs SCHED_FIFO, priority 10" in caplog.text
    else:
        assert seen["after"] == os.SCHED_OTHER
        assert "cannot switch the control loop to SCHED_FIFO" in caplog.text and "CAP_SYS_NICE" in caplog.text
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread untouched
