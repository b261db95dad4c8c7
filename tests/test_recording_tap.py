"""Every frame a link counts is recorded, from one place (the link's tap, armbridge.drivers.link.Link.add_tap).

A real daemon (`armbridge run`, a process) against the simulator on a PTY, with an operator link that
`armbridge disarm` talks to; the recording is read back with the reference `mcap` reader. For each link,
/link/stats frames_out must equal the frames recorded on /mavlink/tx/<link> and frames_in those on
/mavlink/rx/<link>, the host's own HEARTBEATs included; only frames recorded after the last stats
record may be extra (they were counted after it was written).
"""

from __future__ import annotations

import json
import socket
import subprocess
import time

from mcap.reader import make_reader

from armbridge.drivers import armlink
from armbridge.drivers.codec import parse_header
from armbridge.drivers.names import HOST
from tests.e2e import ARMBRIDGE, DaemonProcess, SimulatorProcess, recordings, wait_for, write_config
from tests.link_helpers import free_udp_port

SETPOINT = armlink.MAVLINK_MSG_ID_ARM_SETPOINT


def _msgid(frame: bytes) -> int:
    return parse_header(frame).msgid




def _read(path):
    """(last /link/stats record per link, its log time) and every raw frame as (topic, log time, bytes)."""
    stats, frames = {}, []
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
            if channel.topic == "/link/stats":
                d = json.loads(message.data)
                stats[d["link"]] = (d, message.log_time)
            elif channel.topic.startswith("/mavlink/"):
                frames.append((channel.topic, message.log_time, bytes(message.data)))
    return stats, frames


def _heartbeats_from(frames, src) -> int:
    mav = armlink.MAVLink(None, 0, 0)
    n = 0
    for _topic, _t, data in frames:
        for m in mav.parse_buffer(data) or []:
            n += m.get_msgId() == armlink.MAVLINK_MSG_ID_HEARTBEAT and \
                (m.get_srcSystem(), m.get_srcComponent()) == src
    return n


def test_link_stats_count_exactly_the_recorded_frames_heartbeats_included(tmp_path):
    port = free_udp_port()
    out = tmp_path / "logs"
    cfg = write_config(tmp_path)
    with SimulatorProcess(scenario="tremor", rate_hz=250, baud=921600, seed=1,
                          extra=["--param", "WD_TIMEOUT_MS=400"]) as sim:
        d = DaemonProcess(sim.device, out, cfg,
                          ["--operator", f"udp://127.0.0.1:{port}?listen=1", "--duration", "5"]).start()
        assert wait_for(lambda: "DISCONNECTED -> DISARMED" in d.log, 30), d.log[-2000:]
        time.sleep(1.5)  # a few of the host's 1 Hz HEARTBEATs on every link
        r = subprocess.run(ARMBRIDGE + ["disarm", "--to", f"udp://127.0.0.1:{port}"], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 0, r.stdout + r.stderr
        assert d.wait(30) == 0, d.log[-2000:]
    files = recordings(out)
    assert len(files) == 1
    stats, frames = _read(files[0])
    assert {"arm", "operator"} <= set(stats), sorted(stats)
    for link, (st, t_stats) in stats.items():
        rx = [f for f in frames if f[0] == f"/mavlink/rx/{link}"]
        tx = [f for f in frames if f[0] == f"/mavlink/tx/{link}"]
        # frames are read at the top of a loop turn, before the stats time is taken: exact
        assert st["frames_in"] == sum(1 for f in rx if f[1] <= t_stats) > 0, (link, st["frames_in"], len(rx))
        # a frame sent later in the stats record's own loop turn (a parameter request, a command, the
        # HEARTBEAT that send() adds when due) is counted in it with a later time; set-points never are
        # (they go out from the tick, before). Nothing else may differ.
        before = sum(1 for f in tx if f[1] <= t_stats)
        late = sum(1 for f in tx if t_stats < f[1] <= t_stats + 50_000_000 and _msgid(f[2]) != SETPOINT)
        assert before <= st["frames_out"] <= before + late, (link, st["frames_out"], before, late)
        assert st["frames_out"] > 0, link
        assert _heartbeats_from(tx, HOST) >= 2, f"{link}: the host's HEARTBEATs are not in its tx topic"


# --- the tap itself, on real links, and the read id in both recorders ---------------------------------

import itertools  # noqa: E402

import pytest  # noqa: E402
from mcap.reader import SeekingReader  # noqa: E402

from armbridge.recorder import ProcessRecorder, RecorderConfig, ThreadRecorder  # noqa: E402
from armbridge.drivers.link import open_link  # noqa: E402

_names = itertools.count()
META = {"armbridge": {"version": "0", "dialect_hash": "x", "started_utc": "2026-12-15T00:00:00+00:00",
                      "config_toml": "", "calibration": "{}"}}


def _state(mav, seq: int, t_us: int) -> bytes:
    return armlink.MAVLink_arm_joint_state_message(t_us, 0, [0] * 6, [0.0] * 6, seq, 0, [0] * 6).pack(mav)


def _pair(**host_kw):
    name = f"tap{next(_names)}"
    host = open_link(f"loop://{name}", name="arm", **host_kw).open()
    dev = open_link(f"loop://{name}", name="dev", source_system=1, source_component=1, heartbeat=False).open()
    return host, dev


def _recv_all(link, n: int) -> list:
    got = []
    while len(got) < n:
        rx = link.recv(timeout=2.0)
        assert rx is not None, f"{len(got)} of {n} frames"
        got.append(rx)
    return got


def test_the_tap_sees_accepted_frames_and_every_written_one_including_heartbeats():
    host, dev = _pair()  # the host link sends its own 1 Hz HEARTBEAT from within send()/recv()
    seen = []
    host.add_tap(lambda *a: seen.append(a))
    try:
        mav = armlink.MAVLink(None, 1, 1)
        good = _state(mav, 1, 10)
        bad = bytearray(_state(mav, 2, 20))
        bad[-1] ^= 0xFF  # CRC error: counted, not a frame
        dev.send_raw(good + bytes(bad) + _state(mav, 3, 30))
        rxs = _recv_all(host, 2)
        host.send(armlink.MAVLink_statustext_message(6, b"hi"))
        st = host.stats
        rx_taps = [s for s in seen if s[0] == "rx"]
        tx_taps = [s for s in seen if s[0] == "tx"]
        assert [s[1] for s in rx_taps] == [r.raw for r in rxs] and len(rx_taps) == st.frames_in == 2
        assert st.crc_errors == 1
        assert {s[3] for s in rx_taps} == {rxs[0].read_id} == {rxs[1].read_id} == {host.read_id}
        assert [s[2] for s in rx_taps] == [r.t_ns for r in rxs]
        assert len(tx_taps) == st.frames_out == 2  # the link's own HEARTBEAT, then the STATUSTEXT
        ids = [armlink.MAVLink(None, 0, 0).parse_char(s[1]).get_msgId() for s in tx_taps]
        assert ids == [armlink.MAVLINK_MSG_ID_HEARTBEAT, armlink.MAVLINK_MSG_ID_STATUSTEXT]
        # tx: the last completed read (none yet when recv() sent the HEARTBEAT before reading)
        assert [s[3] for s in tx_taps] == [0, host.read_id] and host.read_id >= 1
    finally:
        host.close(), dev.close()


def test_a_tap_that_raises_is_counted_and_the_frame_still_arrives():
    host, dev = _pair(heartbeat=False)

    def broken(*_):
        raise RuntimeError("listener bug")
    host.add_tap(broken)
    try:
        dev.send(armlink.MAVLink_statustext_message(6, b"x"))
        assert _recv_all(host, 1)[0].msg.get_type() == "STATUSTEXT"
        assert host.send(armlink.MAVLink_statustext_message(6, b"y")).written
        assert host.stats.tap_errors == 2
        host.remove_tap(broken)
        host.send(armlink.MAVLink_statustext_message(6, b"z"))
        assert host.stats.tap_errors == 2
    finally:
        host.close(), dev.close()


@pytest.mark.parametrize("kind", [ThreadRecorder, ProcessRecorder])
def test_each_raw_frame_is_recorded_with_its_read_id_as_mcap_sequence(tmp_path, kind):
    from armbridge.topics import RAW_READ_ID_METADATA
    rec = kind(RecorderConfig(out_dir=tmp_path, prefix="tap"), metadata=META)
    rec.start()
    host, dev = _pair(heartbeat=False)
    host.add_tap(rec.tap("arm"))
    mav = armlink.MAVLink(None, 1, 1)
    try:
        reads = []
        for burst in range(3):
            dev.send_raw(b"".join(_state(mav, 3 * burst + k, 100 * (3 * burst + k) + 1) for k in range(3)))
            reads.append([r.read_id for r in _recv_all(host, 3)])
            host.send(armlink.MAVLink_statustext_message(6, b"answer"))
        for k in range(3):
            rec.write("/bridge/state", 10 + k, {"state": "DISARMED", "previous": "DISARMED", "event": "x",
                                                "reason": ""})
        rec.flush()
    finally:
        host.close(), dev.close()
        rec.close()
    assert [len(set(r)) for r in reads] == [1, 1, 1] and len({r[0] for r in reads}) == 3
    with open(rec.stats.files[0], "rb") as fh:
        got = list(SeekingReader(fh).iter_messages(log_time_order=False))
    seq = {}
    for _s, ch, m in got:
        seq.setdefault(ch.topic, []).append(m.sequence)
        if ch.topic.startswith("/mavlink/"):
            assert dict(ch.metadata) == RAW_READ_ID_METADATA
        else:
            assert dict(ch.metadata) == {}
    assert seq["/mavlink/rx/arm"] == [rid for r in reads for rid in r]
    assert seq["/mavlink/tx/arm"] == [r[0] for r in reads]  # each answer carries the read it followed
    assert seq["/bridge/state"] == [0, 1, 2]  # typed topics: the per-topic counter, as before


@pytest.mark.parametrize("with_read_ids", [True, False])
def test_replay_skips_a_state_only_when_a_newer_one_came_in_the_same_read(tmp_path, with_read_ids):
    """Two reads whose frames got the same receive time (a coarse clock): by read id they are two reads
    and both states were acted on; a recording without read ids (made before the tap) keeps the old rule,
    one read per receive time, where the first state of the pair was skipped."""
    from armbridge import synergy as syn
    from armbridge.offline.recording import load_session
    from armbridge.offline.replay import _config_for, reconstruct_ticks

    rec = ThreadRecorder(RecorderConfig(out_dir=tmp_path, prefix="r"), metadata=META)
    rec.start()
    mav = armlink.MAVLink(None, 1, 1)
    t = 1_000_000_000
    plan = [(1, t, 1), (2, t + 2_000_000, 2), (3, t + 2_000_000, 3), (4, t + 4_000_000, 3),
            (5, t + 6_000_000, 4)]  # (state seq, receive time, read id): reads 2 and 3 share a time
    for seq, t_rx, read_id in plan:
        rec.write_raw("arm", "rx", _state(mav, seq, seq * 2000), t_rx, read_id if with_read_ids else None)
    rec.close()
    session = load_session(rec.stats.files, topics=["/mavlink/*"])
    assert session.raw["/mavlink/rx/arm"].read_ids is with_read_ids
    ticks = reconstruct_ticks(session, _config_for(session, None), syn)
    if with_read_ids:
        assert ticks.state_seq.tolist() == [1, 2, 4, 5]  # 3 was skipped: 4 came in its read
    else:
        assert ticks.state_seq.tolist() == [1, 3, 4, 5]  # 2 was skipped: 3 had the same receive time
