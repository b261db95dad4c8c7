"""Bursty delivery: the simulator's USB-serial adapters (firmware_sim/usb_serial.py) release bytes as an
FTDI chip or a CDC-ACM device would, and the host's detector (drivers/arrival.py, fed by armbridge.drivers.link on
every read) tells bursts from a merely late host, exposes it in the link's stats and logs it once."""

from __future__ import annotations

import logging
import time

import pytest

from armbridge.drivers.arrival import ArrivalMonitor, classify, summarize
from armbridge.drivers.link import open_link
from armbridge.firmware_sim.simulator import SimConfig, Simulator
from armbridge.firmware_sim.usb_serial import Adapter, CdcDelivery, FtdiDelivery, ShapedTransport


# ---- the adapters, pure ------------------------------------------------------------------------

def test_ftdi_full_packets_go_at_once_the_rest_on_the_timer():
    d = FtdiDelivery(latency_timer_s=0.016, packet_bytes=62, t0=0.0)
    d.push(bytes(90), 0.0)
    assert len(d.released(0.0)) == 62            # a full packet: at once, and the timer restarts
    assert d.held == 28 and d.next_release(0.0) == pytest.approx(0.016)
    assert d.released(0.0159) == b""
    assert len(d.released(0.016)) == 28           # the timer expired: the partial packet goes
    assert d.next_release(0.02) == float("inf")
    # idle: the chip's status packets keep the timer on its grid (0.016 + k * 0.016)
    d.push(bytes(10), 0.100)
    assert d.next_release(0.100) == pytest.approx(0.112 - 0.100)
    assert d.released(0.111) == b"" and len(d.released(0.112)) == 10


def test_ftdi_bytes_beyond_a_packet_wait_for_the_next_bytes():
    d = FtdiDelivery(0.016, 62)
    out = []
    for k in range(4):                             # 125 bytes a period, 2 ms apart
        d.push(bytes(125), k * 0.002)
        out.append(len(d.released(k * 0.002)))
    assert out == [124, 124, 124, 124] and d.held == 4  # 1 byte a period stays behind, then 2, 3, 4 ...


def test_cdc_delivers_at_the_end_of_each_usb_frame():
    d = CdcDelivery(frame_s=0.001)
    d.push(b"a", 0.0003)
    d.push(b"b", 0.0009)
    d.push(b"c", 0.0010)
    assert d.released(0.00099) == b"" and d.next_release(0.0005) == pytest.approx(0.0005)
    assert d.released(0.001) == b"ab" and d.held == 1
    assert d.released(0.0025) == b"c" and d.held == 0


class _Inner:
    device, peer_generation = "fake", 0

    def __init__(self):
        self.writes, self.accept = [], 1 << 30

    def write(self, data):
        n = min(len(data), self.accept)
        self.writes.append(bytes(data[:n]))
        return n

    def close(self):
        pass


def test_shaped_transport_keeps_what_the_os_did_not_take():
    now = [0.0]
    inner = _Inner()
    t = ShapedTransport(inner, Adapter("cdc", frame_s=0.001), clock=lambda: now[0])
    assert t.write(b"x" * 100) == 100 and inner.writes == []
    inner.accept = 30
    now[0] = 0.001
    assert t.pump() == pytest.approx(0.001)       # 70 bytes still to hand over: retry soon
    inner.accept = 1000
    assert t.pump() == float("inf")
    assert b"".join(inner.writes) == b"x" * 100 and t.releases == 1


# ---- the detector, pure ------------------------------------------------------------------------

def test_regular_delivery_and_a_late_host_are_not_bursty():
    gaps = [2000.0] * 400
    frames = [2] * 400
    for k in range(0, 400, 7):                    # the host late now and then: several periods in one read
        gaps[k], frames[k] = 8000.0, 8
    s = summarize(gaps, frames, [125] * 400)
    assert not s.bursty and s.message == "" and s.gap_p50_us == 2000.0


def test_16_ms_bursts_name_the_latency_timer():
    s = summarize([16000.0 + (k % 3) * 100 for k in range(200)], [8] * 200, [500] * 200, "/dev/ttyUSB3")
    assert s.bursty and s.burst_ms == pytest.approx(16.1)
    assert s.message.startswith("frames arrive in bursts of ~16 ms (8 frames a read): is the adapter's latency "
                                "timer at its 16 ms default? set it to 1 ms")
    assert "/sys/bus/usb-serial/devices/ttyUSB3/latency_timer" in s.message
    assert classify(10, 16000.0, 8.0) == ("", None, "")  # too few reads to say
    assert "CDC-ACM" in classify(100, 1000.0, 4.0)[2]


def test_lumps_of_a_late_host_are_not_blamed_on_the_adapter():
    # the same lumps, but the reading thread waited 4 ms a read for a CPU: the host is late
    cause, ms, msg = classify(200, 6000.0, 6.0, "/dev/ttyUSB0", run_wait_per_read_us=4000.0)
    assert cause == "host" and ms == 6.0
    assert "this host reads late" in msg and "4.0 ms a read for a CPU" in msg and "latency" not in msg
    assert classify(200, 6000.0, 6.0, run_wait_per_read_us=50.0)[0] == "adapter"
    s = summarize([6000.0] * 200, [6] * 200, [750] * 200, run_wait_per_read_us=4000.0)
    assert not s.bursty and s.cause == "host" and s.run_wait_per_read_us == 4000.0


def test_monitor_takes_the_run_queue_wait_per_read():
    wait = [0]

    def run_wait_ns():
        return wait[0]

    m = ArrivalMonitor("/dev/ttyUSB0", run_wait_ns)
    for k in range(1000):
        wait[0] += 5_000_000   # 5 ms a read waiting for a CPU, reads 6 ms apart with 6 frames each
        m.on_read(k * 6_000_000, 750, 6)
    assert m.summary.cause == "host" and not m.summary.bursty
    assert m.summary.run_wait_per_read_us == pytest.approx(5000.0)


def test_monitor_reports_once():
    m = ArrivalMonitor("/dev/ttyUSB0")
    first = [m.on_read(k * 16_000_000, 500, 8) for k in range(1000)]
    hits = [r for r in first if r is not None]
    assert len(hits) == 1 and hits[0].bursty and m.summary.bursty and m.summary.reads == 512


def test_the_link_recomputes_its_summary_while_idle_not_between_a_read_and_its_frames(monkeypatch):
    """The summary (sorts over the window, the schedstat read: 0.1-1 ms) used to run inside the read, before
    recv() handed over that read's frames: every 128th tick's set-point waited for it (at 1 kHz, receive ->
    send a median 0.7 ms on those ticks against 0.25 ms). Now it runs when recv() finds nothing to read: each time,
    every frame read so far has been handed over, and the summary still follows the reads."""
    from armbridge.drivers import armlink
    name = f"arrival-idle-{time.monotonic_ns()}"
    writer = open_link(f"loop://{name}", heartbeat=False, name="w", source_component=1).open()
    reader = open_link(f"loop://{name}", heartbeat=False, name="r").open()
    from armbridge.drivers import arrival
    seen, delivered = [], [0]
    real = arrival.summarize

    def spy(*a, **k):
        seen.append((reader.pending, delivered[0], reader._c["frames_in"]))
        return real(*a, **k)
    monkeypatch.setattr(arrival, "summarize", spy)
    try:
        msg = armlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
        for _ in range(300):
            writer.send(msg)
            assert reader.recv(timeout=2.0) is not None
            delivered[0] += 1
            assert reader.recv(timeout=0) is None  # idle: nothing to read
    finally:
        writer.close()
        reader.close()
    assert len(seen) >= 2  # due after 128 and 256 reads (and each second)
    assert all(pending == 0 and got == frames_in for pending, got, frames_in in seen), seen
    assert reader.stats.arrival["reads"] >= 128


# ---- end to end: the simulator's adapter, the host's link --------------------------------------

def _link_stats(cfg: SimConfig, seconds: float):
    sim = Simulator(cfg)
    device = sim.start()
    try:
        link = open_link(device, heartbeat=True, name="arm")
        with link:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                link.recv(timeout=0.05)
            return link.stats.arrival
    finally:
        sim.stop()


def test_an_ftdi_adapter_at_its_16_ms_default_is_detected_and_logged_once(caplog):
    # a high-speed chip's 510-byte packets at 250 Hz (125 bytes a period): the latency timer decides
    caplog.set_level(logging.WARNING, logger="armbridge.drivers.link")
    a = _link_stats(SimConfig(rate_hz=250, adapter="ftdi", ftdi_packet_bytes=510, latency_timer_ms=16), 3.5)
    assert a["bursty"], a
    assert 12 <= a["burst_ms"] <= 20 and a["frames_per_read_p50"] >= 6
    lines = [r.getMessage() for r in caplog.records if "bursts" in r.getMessage()]
    assert len(lines) == 1 and "latency timer at its 16 ms default" in lines[0]


def test_no_adapter_is_not_bursty():
    a = _link_stats(SimConfig(rate_hz=250), 1.5)
    assert a["reads"] >= 64 and not a["bursty"], a


def test_adapter_options_are_checked():
    with pytest.raises(ValueError, match="real-time mode"):
        Simulator(SimConfig(lockstep=True, adapter="ftdi"))
    with pytest.raises(ValueError, match="1..255 ms"):
        Simulator(SimConfig(adapter="ftdi", latency_timer_ms=0.5))
    with pytest.raises(ValueError, match="unknown USB-serial adapter"):
        Simulator(SimConfig(adapter="usb3"))
