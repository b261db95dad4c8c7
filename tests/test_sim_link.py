"""The paced UART: output limited to baud/10 bytes/s, overload queues then drops (counted); the
streaming gate; the transducer board's stream."""

from __future__ import annotations

import time

from armbridge.drivers import armlink as al
from armbridge.firmware_sim import SimConfig, Simulator
from armbridge.firmware_sim.testhost import ScriptedHost, connected
from armbridge.firmware_sim.transport import TokenBucket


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
        # ~5x the line: most frames cannot go. A share of what the simulator made, not a count: a loaded
        # machine runs fewer periods (it skips them rather than bursting): 460 dropped once, < 500 wanted
        st = sim.stats
        assert st["tx_overflow_frames"] > 0.5 * st["frames_generated"] > 200, st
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


def test_hostile_input_is_counted_not_fatal():
    """Random bytes, bad-CRC frames, bit-flipped set-points, a PARAM_SET with a non-UTF-8 name, reads of
    unknown names/indices, a NaN command parameter and set-points for another component: the simulator
    keeps running, counts the bad frames, rejects (and counts) the NaN set-point, ignores the rest."""
    import random

    with connected(SimConfig(lockstep=True, lockstep_timeout_s=0.01)) as (sim, host):
        rnd = random.Random(1)
        host.write(bytes(rnd.randrange(256) for _ in range(5000)))
        host.send(al.MAVLink_param_set_message(1, 1, b"\xff\xfe\x80abc", 1.0, al.MAV_PARAM_TYPE_REAL32))
        host.send(al.MAVLink_param_request_read_message(1, 1, b"\xff\xfe", -1))
        host.send(al.MAVLink_param_request_read_message(1, 1, b"", 9999))
        host.send(al.MAVLink_command_long_message(1, 1, al.MAV_CMD_COMPONENT_ARM_DISARM, 0, float("nan"),
                                                  0, 0, 0, 0, 0, 0))
        host.send(al.MAVLink_arm_setpoint_message(0, 0, [float("nan")] * 6, 0, 0, 1, 1))
        host.send(al.MAVLink_arm_setpoint_message(0, 0, [9.0] * 6, 0, 0, 1, 7))
        for _ in range(50):
            b = bytearray(al.MAVLink_arm_setpoint_message(0, 0, [0.0] * 6, 0, 0, 1, 1).pack(host.mav))
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
            host.write(bytes(b))
        host.heartbeat()
        msgs = []
        s = host.run(30, on_msg=msgs.append)
        assert len(s) == 30 and sim.error is None
        assert sim.stats["rx_bad"] > 40
        assert sim.controller.rejected_setpoints == 1
        assert sim.controller.state == al.ARM_CONTROLLER_STATE_DISABLED
        assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [al.MAV_RESULT_DENIED]
        assert sim.params.rejected == 1


def test_input_is_paced_to_the_line():
    """At 115200 baud the simulator accepts at most ~11520 B/s: 8000 bytes sent at once are not all read
    after 0.3 s, and are all read (and decoded) after 1 s."""
    with connected(SimConfig(lockstep=False, baud=115200)) as (sim, host):
        time.sleep(0.2)
        hb = al.MAVLink_heartbeat_message(al.MAV_TYPE_ONBOARD_CONTROLLER, al.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        frames = b""
        while len(frames) < 8000:
            frames += hb.pack(host.mav)
            host.mav.seq = (host.mav.seq + 1) % 256
        n0 = sim.stats["rx_bytes"]
        f0 = sim.stats["rx_frames"]
        host.write(frames)
        time.sleep(0.3)
        early = sim.stats["rx_bytes"] - n0
        assert early < 0.6 * 11520 + 600, early
        t0 = time.monotonic()
        while sim.stats["rx_bytes"] - n0 < len(frames) and time.monotonic() - t0 < 3.0:
            time.sleep(0.05)
        assert sim.stats["rx_bytes"] - n0 == len(frames)
        assert sim.stats["rx_frames"] - f0 == len(frames) // len(hb.pack(host.mav))


def test_simulator_shares_only_the_dialect():
    """firmware_sim imports the dialect (armbridge.drivers.armlink, and armbridge.drivers.names: the
    dialect's component ids and movement types, plain constants) and nothing else of the host: not bridge/,
    not the host's codec (armbridge.drivers.codec), armbridge.drivers.link or armbridge.drivers.signing:
    checked on the source (every import statement) and on sys.modules of a fresh interpreter."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    allowed = ("armbridge.drivers.armlink", "armbridge.drivers.names")
    pkg = Path(__file__).resolve().parents[1] / "firmware_sim"
    for path in pkg.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [f"{node.module}.{a.name}" if node.module in ("armbridge", "armbridge.drivers")
                         else node.module or "" for a in node.names]
            else:
                names = []
            for n in names:
                # armbridge.firmware_sim.*: its own; armbridge.drivers.armlink / .names: the dialect
                assert not n.startswith("armbridge.") or n.startswith("armbridge.firmware_sim") or n in allowed, \
                    f"{path.name} imports {n}"
    # the parent package armbridge (bridge/__init__.py: the version string) is loaded, nothing else of the host
    code = ("import sys, armbridge.firmware_sim, armbridge.firmware_sim.cli, armbridge.firmware_sim.testhost; "
            "bad = [m for m in sys.modules if m.startswith('armbridge.') and not m.startswith('armbridge.firmware_sim')"
            f" and m not in {allowed!r} and m != 'armbridge.drivers']; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
