"""`armbridge run --foxglove`: the session live over the Foxglove WebSocket protocol (docs/console.md).

The feed the loop writes into (bounded, drop-oldest, decimated, transitions never pushed out), the tee that
sends every typed topic to the recording and the feed, and a real daemon + simulator served to Foxglove
WebSocket clients: every advertised channel is a topic of the recording with the recording's schema and
receives messages valid against it; a hostile client's publish / parameter / service requests are refused
and change nothing; a client that stops reading holds nobody up.
"""

from __future__ import annotations

import json
import re
import struct
import time

import pytest

from armbridge import topics
from armbridge.live.feed import DECIMATED, LiveFeed, Tee
from armbridge.live.foxglove_server import LiveAddrError, parse_addr

from e2e import DaemonProcess, wait_for, write_config


# ---- the feed and the tee ------------------------------------------------------------------------------
def test_feed_drops_oldest_counts_and_never_pushes_out_a_transition():
    feed = LiveFeed(rate_hz=1000.0, queue_len=10)
    feed.write(topics.BRIDGE_STATE, 0, {"state": "DISARMED"}, critical=True)
    for k in range(1000):
        assert feed.write(topics.JOINT_STATE, k * 2_000_000, {"seq": k}) is True
    assert feed.stats.offered == 1001 and feed.stats.dropped == 990
    got = feed.take()
    assert got[0] == (topics.BRIDGE_STATE, 0, {"state": "DISARMED"})  # transitions first, not dropped
    assert [m["seq"] for _, _, m in got[1:]] == list(range(990, 1000))  # the newest ten survived
    assert feed.take() == []


def test_feed_decimates_per_tick_topics_by_log_time_and_passes_the_rest():
    feed = LiveFeed(rate_hz=30.0, queue_len=100_000)
    for k in range(1000):  # 1 s of 1 kHz ticks
        t = k * 1_000_000
        feed.write(topics.SETPOINT, t, {"seq": k})
        feed.write(topics.LINK_STATS, t, {"link": "arm" if k % 2 else "transducer"})
    got = feed.take()
    sp = [t for topic, t, _ in got if topic == topics.SETPOINT]
    assert 29 <= len(sp) <= 31 and min(b - a for a, b in zip(sp, sp[1:])) >= 1e9 / 30
    assert sum(topic == topics.LINK_STATS for topic, _, _ in got) == 1000  # not per-tick: whole
    s = feed.stats
    assert s.offered == s.served + s.decimated + s.dropped
    assert topics.LINK_STATS not in DECIMATED and topics.BRIDGE_STATE not in DECIMATED


def test_feed_write_is_cheap():
    feed = LiveFeed(queue_len=4096)
    msg = {"seq": 1}
    t0 = time.perf_counter_ns()
    for k in range(100_000):
        feed.write(topics.JOINT_STATE, k, msg)
    per_us = (time.perf_counter_ns() - t0) / 100_000 / 1e3
    print(f"LiveFeed.write: {per_us:.2f} us per message")
    assert per_us < 20  # measured ~0.2 us; a lock or an encode in there would show


class _Recorder:
    def __init__(self):
        self.raw, self.typed, self.closed = [], [], False
        self.config = object()

    def write_raw(self, link, direction, raw, t_ns, read_id=None):
        self.raw.append(link)
        return True

    def write(self, topic, log_time_ns, message, publish_time_ns=None, critical=False):
        self.typed.append((topic, critical))
        return True

    def close(self, timeout=None):
        self.closed = True


class _Listener(LiveFeed):
    closed = False

    def close(self):
        self.closed = True


def test_tee_sends_typed_topics_to_both_and_raw_frames_to_the_recording_only():
    rec, live = _Recorder(), _Listener()
    tee = Tee(rec, live)
    tee.write(topics.BRIDGE_STATE, 1, {"state": "FAULT"}, critical=True)
    assert tee.write_raw("arm", "rx", b"\xfd", 2) is True
    assert rec.typed == [(topics.BRIDGE_STATE, True)] and rec.raw == ["arm"]
    assert [t for t, _, _ in live.take()] == [topics.BRIDGE_STATE]
    assert tee.config is rec.config
    tee.close()
    assert rec.closed and live.closed
    alone = Tee(None, _Listener())  # --no-record --foxglove
    assert alone.write(topics.SETPOINT, 1, {}) is False and alone.stats.files == [] and alone.paths == []


@pytest.mark.parametrize("addr, want", [("127.0.0.1:8765", ("127.0.0.1", 8765)), (":9000", ("127.0.0.1", 9000)),
                                        ("0", ("127.0.0.1", 0)), ("[::1]:8765", ("::1", 8765))])
def test_parse_addr(addr, want):
    assert parse_addr(addr) == want


@pytest.mark.parametrize("addr", ["localhost:http", "127.0.0.1:70000", "", "x:"])
def test_parse_addr_rejects(addr):
    with pytest.raises(LiveAddrError, match="--foxglove"):
        parse_addr(addr)


def test_a_port_in_use_is_a_startup_error(tmp_path):
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "armbridge.cli", "run", "--link", "loop://x", "--no-record",
                            "--foxglove", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "armbridge run:" in r.stderr and "Traceback" not in r.stderr


def test_a_client_given_topics_subscribes_to_those_alone():
    """The console's client takes only the topics its page shows (armbridge.console.server.LiveClient):
    the server is asked for nothing else, so neither it nor the console spends CPU on /tf and the rest."""
    import threading

    import foxglove

    from armbridge.live.client import FoxgloveClient

    subscribed: list[str] = []

    class Listener:
        def on_subscribe(self, client, channel):
            subscribed.append(channel.topic)

    ctx = foxglove.Context()
    chans = {t: foxglove.Channel(t, message_encoding="json", context=ctx) for t in ("/wanted", "/unwanted")}
    server = foxglove.start_server(host="127.0.0.1", port=0, context=ctx, server_listener=Listener())
    stop = threading.Event()

    def publish():
        while not stop.is_set():
            for t, ch in chans.items():
                ch.log(json.dumps({"t": t}).encode())
            time.sleep(0.01)

    pub = threading.Thread(target=publish, daemon=True)
    pub.start()
    try:
        got = set()
        with FoxgloveClient(f"ws://127.0.0.1:{server.port}", topics=frozenset({"/wanted"})) as c:
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and len(got) < 1:
                m = c.recv(0.1)
                if m is not None:
                    got.add(m[0])
            for _ in range(20):   # and nothing else comes, however long it reads
                m = c.recv(0.02)
                if m is not None:
                    got.add(m[0])
            advertised = {ch["topic"] for ch in c.channels.values()}
    finally:
        stop.set()
        pub.join(2)
        server.stop()
    assert got == {"/wanted"} and advertised == {"/wanted"}
    assert subscribed == ["/wanted"], subscribed


# ---- a real daemon and simulator ----------------------------------------------------------------------
def _port(daemon: DaemonProcess) -> int:
    found = {}

    def announced():
        m = re.search(r"Foxglove live on ws://[^:]+:(\d+)", daemon.log)
        if m:
            found["port"] = int(m.group(1))
        return bool(found) or daemon.proc.poll() is not None

    assert wait_for(announced, 30), daemon.log[-2000:]
    assert found, f"daemon exited:\n{daemon.log[-3000:]}"
    return found["port"]


def _hostile(url: str) -> list[dict]:
    """What a client may send a Foxglove server that means "do something": publish on a topic (an
    arming set-point, a MAVLink arm command), set parameters, call a service. Returns the statuses."""
    from armbridge.drivers import armlink
    from armbridge.drivers.names import GROUND_STATION, HOST
    from armbridge.live.client import FoxgloveClient

    with FoxgloveClient(url) as c:
        for channel in ({"id": 1, "topic": topics.SETPOINT, "encoding": "json", "schemaName": "armbridge.Setpoint"},
                        {"id": 2, "topic": "/mavlink/rx/operator", "encoding": "mavlink", "schemaName": ""}):
            c.send_raw(json.dumps({"op": "advertise", "channels": [channel]}))
        c.send_raw(struct.pack("<BI", 1, 1) + json.dumps({"seq": 1, "state_seq": 1, "velocity": [1.0] * 6,
                                                          "zero": False}).encode())
        mav = armlink.MAVLink(None, srcSystem=GROUND_STATION[0], srcComponent=GROUND_STATION[1])
        arm_cmd = armlink.MAVLink_command_long_message(HOST[0], HOST[1], armlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                       0, 1.0, 0, 0, 0, 0, 0, 0).pack(mav)
        c.send_raw(struct.pack("<BI", 1, 2) + arm_cmd)
        c.send_raw(json.dumps({"op": "setParameters", "parameters": [{"name": "arm", "value": True}], "id": "x"}))
        c.send_raw(json.dumps({"op": "getParameters", "parameterNames": [], "id": "y"}))
        c.send_raw(struct.pack("<BIII", 2, 1, 1, 4) + b"json" + b'{"arm": true}')  # a service call request
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and len(c.statuses) < 4:
            c.recv(0.1)
        return c.statuses


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_a_real_daemon_serves_every_topic_with_the_recordings_schemas_and_nothing_it_receives_arms(tmp_path):
    jsonschema = pytest.importorskip("jsonschema", reason="jsonschema is in the test extra")
    from armbridge.demo import SimulatorProcess
    from armbridge.live.client import FoxgloveClient

    cfg = write_config(tmp_path)
    # the calibration scenario never presses ARM: anything that arms the rig here came over the WebSocket
    with SimulatorProcess(scenario="calibration", rate_hz=250.0, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, tmp_path / "logs", cfg,
                          ["--duration", "8", "--foxglove", "127.0.0.1:0", "--foxglove-rate", "20"]).start()
        try:
            url = f"ws://127.0.0.1:{_port(d)}"
            from websockets.sync.client import connect
            # a client that subscribes and then never reads: the server's per-client backlog takes it
            stalled = connect(url, subprotocols=["foxglove.sdk.v1"], max_queue=1).__enter__()
            stalled.recv(timeout=5)  # serverInfo
            adv = json.loads(stalled.recv(timeout=5))
            stalled.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": c["id"], "channelId": c["id"]} for c in adv["channels"]]}))
            got: dict[str, list] = {}
            with FoxgloveClient(url) as c:
                statuses = _hostile(url)
                end = time.monotonic() + 4.0
                while time.monotonic() < end:
                    m = c.recv(0.2)
                    if m is not None:
                        got.setdefault(m[0], []).append((m[1], m[2]))
                channels = {ch["topic"]: ch for ch in c.channels.values()}
            rc = d.wait(timeout=60)
        finally:
            d.kill()
    assert rc == 0, d.log[-3000:]
    # every advertised channel is a typed topic of the recording, with its schema byte for byte
    assert set(channels) == set(topics.SCHEMAS)
    for topic, ch in channels.items():
        s = topics.SCHEMAS[topic]
        assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("json", s.name, "jsonschema")
        assert ch["schema"].encode() == s.data
    # and every one received messages valid against that schema (/bridge/state: the latched state), but
    # the scene's topics, written only when the daemon was handed a scene (this one was not)
    assert set(got) == set(topics.SCHEMAS) - {topics.SCENE, topics.SCENE_CUP}, {t: len(v) for t, v in got.items()}
    for topic, msgs in got.items():
        validator = jsonschema.Draft202012Validator(json.loads(topics.SCHEMAS[topic].data))
        for _, m in msgs:
            validator.validate(m)
    # decimated: at most 20 Hz of tick data (4 s: <= ~81), far below the 250 Hz of ticks
    n = len(got[topics.JOINT_STATE])
    assert 30 <= n <= 85, n
    t = [t for t, _ in got[topics.JOINT_STATE]]
    assert min(b - a for a, b in zip(t, t[1:])) >= 1e9 / 20
    # view only: every request was refused by the server, and the rig never armed
    assert len(statuses) >= 3 and all(s["level"] == 2 for s in statuses), statuses
    assert all(m["zero"] for _, m in got[topics.SETPOINT])
    assert all(m["state"] != "ACTIVE" for _, m in got[topics.BRIDGE_STATE])
    assert "-> ACTIVE" not in d.log and "arm request" not in d.log
    stalled.close()


@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow): the default run's 10-minute budget
def test_connections_that_hang_up_do_not_flood_the_daemons_log(tmp_path):
    """Anyone can connect to the Foxglove port and hang up before the handshake, as fast as they like:
    the SDK logs each as an ERROR line (~1000/s here), which would bury the daemon's own FAULT lines and
    run into journald's rate limit. At most one such line per 5 s reaches the log, and the next one says
    how many were held back. (Base: 8157 lines in 8 s.)"""
    import socket

    from armbridge.demo import SimulatorProcess

    cfg = write_config(tmp_path)
    with SimulatorProcess(scenario="calibration", rate_hz=250.0, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, tmp_path / "logs", cfg,
                          ["--duration", "8", "--foxglove", "127.0.0.1:0"]).start()
        try:
            port = _port(d)
            end, n = time.monotonic() + 5.5, 0
            while time.monotonic() < end:
                with socket.create_connection(("127.0.0.1", port), timeout=2):
                    n += 1
            assert d.wait(30) == 0, d.log[-2000:]
        finally:
            d.kill()
    lines = [ln for ln in d.log.splitlines() if " foxglove" in ln and ("ERROR" in ln or "WARNING" in ln)]
    assert n > 200, n
    assert 1 <= len(lines) <= 3, (n, lines[:5])
    assert any("held back" in ln for ln in lines), lines
