"""The paced UART: output limited to baud/10 bytes/s, overload queues then drops (counted); the
streaming gate; the transducer board's stream."""

from __future__ import annotations

import time

from drivers import armlink as al
from firmware_sim import SimConfig, Simulator
from firmware_sim.testhost import ScriptedHost, connected
from firmware_sim.transport import TokenBucket


def _bytes_rate(host, seconds):
    t0 = time.monotonic()
    n0 = host.rx_bytes
    while time.monotonic() - t0 < seconds:
        host.recv(0.05)
    return (host.rx_bytes - n0) / (time.monotonic() - t0)


def test_overload_is_paced_to_the_line_and_counted():
    """500 Hz state + transducer at 115200 baud (~5x the line): the host receives at most the line rate
    (11520 B/s, and at least 80 % of it), whole frames only (no bad data), and the simulator counts the
    frames it dropped at the full transmit queue."""
    with connected(SimConfig(lockstep=False, baud=115200)) as (sim, host):
        host.recv(0.3)
        rate = _bytes_rate(host, 1.0)
        assert 0.8 * 11520 < rate < 1.05 * 11520, rate
        assert sim.stats["tx_overflow_frames"] > 500
        assert host.bad_frames == 0


def test_within_budget_nothing_is_lost():
    """At 921600 baud and 500 Hz (68 % of the line) every state frame arrives, seq contiguous, no drops."""
    with connected(SimConfig(lockstep=False)) as (sim, host):
        s = host.run(300, timeout=10.0)
        assert len(s) == 300 and all(b.seq == a.seq + 1 for a, b in zip(s, s[1:]))
        assert sim.stats["tx_overflow_frames"] == 0


def test_streams_only_after_the_host_spoke():
    """Before the host sends a valid frame only HEARTBEATs (1 Hz, both components) come out; after its
    HEARTBEAT joint state and transducer samples (compid 158) stream at the state rate."""
    sim = Simulator(SimConfig(lockstep=False))
    dev = sim.start()
    try:
        with ScriptedHost(dev) as host:
            msgs = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.2:
                msgs += host.recv(0.1)
            types = {m.get_type() for m in msgs}
            assert types == {"HEARTBEAT"}
            assert {m.get_srcComponent() for m in msgs} == {1, 158}
            assert 2 <= len(msgs) <= 6
            host.heartbeat()
            msgs = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5:
                msgs += host.recv(0.1)
            st = [m for m in msgs if m.get_type() == "ARM_JOINT_STATE"]
            tr = [m for m in msgs if m.get_type() == "ARM_TRANSDUCER"]
            assert len(st) > 150 and abs(len(tr) - len(st)) <= 3
            assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 158 for m in tr)
            assert all(m.get_srcComponent() == 1 for m in st)
    finally:
        sim.stop()


def test_transducer_rate_parameter():
    """TRANS_HZ = 100 with the state at 500 Hz: one transducer sample per five state frames."""
    with connected(SimConfig(lockstep=True, transducer_rate_hz=100)) as (sim, host):
        msgs = []
        s = host.run(200, on_msg=msgs.append)
        tr = [m for m in msgs if m.get_type() == "ARM_TRANSDUCER"]
        assert 38 <= len(tr) <= 42


def test_token_bucket():
    """The bucket refills at baud/10 B/s up to its burst; wait_for says how long until n bytes fit."""
    b = TokenBucket(921600, burst=500, t0=0.0)
    assert b.available(0.0) == 500
    b.take(500)
    assert b.available(0.001) == 92
    assert abs(b.wait_for(184, 0.001) - (184 - 92.16) / 92160) < 1e-12
    assert b.available(10.0) == 500
    assert TokenBucket(0, 10).available(0.0) > 1 << 20
