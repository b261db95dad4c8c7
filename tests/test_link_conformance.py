"""Link conformance: the same behaviour over a real PTY pair, UDP, TCP and the in-process loop.

The far end of each transport is a raw peer (plain fd / socket) driven with frames packed by the
generated codec, so what is tested is the link itself: framing, decoding, counters, signing, cleanup.
"""

from __future__ import annotations

import os
import socket
import time

import pytest

from armbridge.drivers import armlink
from armbridge.drivers.link import (LinkInitializationError, LinkOperationError, Received, open_link)
from armbridge.drivers.signing import SigningConfig
from tests.link_helpers import (TRANSPORTS, Packer, drain_until_bytes, live_threads, make_transport,
                                open_fds, recv_n)

KEY = bytes(range(32))


def custom_messages() -> list[armlink.MAVLink_message]:
    """One of each armlink message, with float32-exact values and no 0xFD/0xFE bytes in the frames."""
    return [
        armlink.MAVLink_arm_joint_state_message(
            time_usec=123456789012, setpoint_time_usec=123456700000, position=[1, -5, 300000, -400000, 5, 6],
            velocity=[0.5, -1.25, 2.0, -3.5, 4.75, 0.0], seq=1001, setpoint_seq=1000, flags=[1, 2, 4, 8, 16, 64]),
        armlink.MAVLink_arm_setpoint_message(
            time_usec=123456789999, state_time_usec=123456789012, velocity=[0.125, -0.25, 0.5, -1.0, 1.5, 0.0],
            seq=77, state_seq=1001, target_system=1, target_component=1),
        armlink.MAVLink_arm_transducer_message(
            time_usec=90000000000, channels=[32768, 49152, 16384, 1], seq=4242, buttons=3, selector=2),
        armlink.MAVLink_arm_controller_status_message(
            time_usec=55555555, fault_flags=2 | 32, rejected_setpoints=9, watchdog_trips=3, state=2,
            joint_flags=[1, 1, 0, 0, 64, 1]),
    ]


def pack_clean(fw: Packer, msg, corrupt_at: int | None = None) -> bytes:
    """Pack `msg` (burning sequence numbers if needed) so that no start marker appears after byte 0,
    optionally with one payload byte corrupted: such a bad frame's fate is exactly predictable."""
    for _ in range(256):
        f = bytearray(fw.pack(msg))
        if corrupt_at is not None:
            f[corrupt_at] ^= 0x55
        if 0xFD not in f[1:] and 0xFE not in f[1:]:
            return bytes(f)
    raise AssertionError("no clean packing found")


def seq_gaps_of(frames: list[bytes]) -> int:
    seqs = [f[4] for f in frames]
    return sum((b - a - 1) % 256 for a, b in zip(seqs, seqs[1:]))


def fields(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return d


@pytest.fixture(params=TRANSPORTS)
def transport(request):
    fds, threads = open_fds(), live_threads()
    link, peer = make_transport(request.param)
    yield request.param, link, peer
    link.close()
    peer.close()
    assert open_fds() == fds, "the link leaked file descriptors"
    assert live_threads() <= threads, "the link left threads behind"


def test_round_trip_of_every_custom_message(transport):
    """Every armlink message sent by the peer arrives with exactly its fields, exact raw bytes and a host
    receive time; every message the link sends arrives at the peer as exactly Sent.raw."""
    kind, link, peer = transport
    fw = Packer(1, 1)
    msgs = custom_messages()
    frames = [fw.pack(m) for m in msgs]
    t0 = time.time_ns()
    for f in frames:
        peer.write(f)
    got = recv_n(link, len(msgs))
    t1 = time.time_ns()
    assert [fields(r.msg) for r in got] == [fields(m) for m in msgs]
    assert [r.raw for r in got] == frames
    assert all(isinstance(r, Received) and t0 <= r.t_ns <= t1 for r in got)
    assert all(r.msg.get_srcSystem() == 1 and r.msg.get_srcComponent() == 1 for r in got)

    sent = [link.send(m) for m in msgs]
    assert all(s.written for s in sent)
    wire = peer.read_until(sum(len(s.raw) for s in sent))
    assert wire == b"".join(s.raw for s in sent)
    decoder = armlink.MAVLink(None)
    decoded = decoder.parse_buffer(wire)
    assert [fields(m) for m in decoded] == [fields(m) for m in msgs]
    assert [(m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) for m in decoded] == \
        [(1, 191, i) for i in range(len(msgs))]

    s = link.stats
    assert (s.frames_in, s.bytes_in, s.frames_out, s.bytes_out) == \
        (4, sum(map(len, frames)), 4, sum(len(x.raw) for x in sent))
    assert (s.crc_errors, s.bytes_discarded, s.seq_gaps, s.signature_rejects, s.unsigned_rejected) == (0, 0, 0, 0, 0)
    assert set(link.peers) == {(1, 1)} and link.peers[(1, 1)].frames == 4


def test_frame_split_at_every_byte_boundary(transport):
    """A frame written in two parts, split at each byte boundary, yields nothing after the first part
    and exactly the frame after the second."""
    kind, link, peer = transport
    fw = Packer(1, 1)
    total = 0
    msg = custom_messages()[0]
    frame = fw.pack(msg)
    for k in range(1, len(frame)):
        frame = fw.pack(msg)
        peer.write(frame[:k])
        total += k
        assert drain_until_bytes(link, total) == []
        peer.write(frame[k:])
        total += len(frame) - k
        got = drain_until_bytes(link, total)
        assert len(got) == 1 and got[0].raw == frame and fields(got[0].msg) == fields(msg)
    s = link.stats
    assert s.frames_in == len(frame) - 1
    assert (s.crc_errors, s.bytes_discarded) == (0, 0)
    assert s.seq_gaps == 0  # gaps count between frames heard; the unsent seq 0 came before them


def test_garbage_truncated_and_corrupted_frames_are_counted_exactly(transport):
    """Line noise, truncated frames and corrupted frames between valid frames: every valid frame is
    decoded in order, every bad one is counted, and the byte accounting is exact."""
    kind, link, peer = transport
    fw = Packer(1, 1)
    msgs = custom_messages()
    garbage = bytes((i * 37 + 11) % 251 for i in range(40))
    assert 0xFD not in garbage and 0xFE not in garbage
    stream, valid, bad_frames = [], [], 0
    discarded = 0
    for i in range(12):
        f = fw.pack(msgs[i % 4])
        valid.append(f)
        stream.append(f)
        kind_i = i % 3
        if kind_i == 0:
            stream.append(garbage[: 5 + i])
            discarded += 5 + i
        elif kind_i == 1:
            t = pack_clean(fw, msgs[(i + 1) % 4])[: 9 + i]  # truncated: its length eats the next frame
            stream.append(t)
            discarded += len(t)
            bad_frames += 1
        else:
            c = pack_clean(fw, msgs[(i + 2) % 4], corrupt_at=12)  # payload corrupted: CRC fails
            stream.append(c)
            discarded += len(c)
            bad_frames += 1
    tail = fw.pack(msgs[0])
    valid.append(tail)
    stream.append(tail)
    blob = b"".join(stream)
    peer.write(blob)   # about 1.5 KiB: fits a PTY's input queue without a reader
    got = drain_until_bytes(link, len(blob))
    assert [r.raw for r in got] == valid
    s = link.stats
    assert s.bytes_in == len(blob)
    assert s.frames_in == len(valid)
    assert s.crc_errors == bad_frames
    assert s.bytes_discarded == discarded
    assert s.bytes_in == sum(map(len, valid)) + s.bytes_discarded
    assert s.seq_gaps == seq_gaps_of(valid) >= bad_frames  # each bad frame took a sequence number


def test_false_start_bytes_in_noise_do_not_swallow_valid_frames(transport):
    """Noise full of start markers (0xFD, 0xFE) and bogus lengths: every valid frame after it is still
    decoded and every byte is accounted for."""
    kind, link, peer = transport
    fw = Packer(1, 1)
    msgs = custom_messages()
    noise = bytes([0xFD, 0x40, 0x00, 0x00, 0xFE, 0x10, 0xFD, 0xFF, 0x01, 0x02, 0xFD])
    valid, blob = [], b""
    for i in range(6):
        f = fw.pack(msgs[i % 4])
        valid.append(f)
        blob += noise + f
    # A false start byte with a large length holds the parser until that many bytes came (up to 280):
    # frames behind it are delayed, never lost. Enough clean frames at the end settle the last one.
    for i in range(8):
        f = fw.pack(msgs[i % 4])
        valid.append(f)
        blob += f
    peer.write(blob)
    got = drain_until_bytes(link, len(blob))
    raws = [r.raw for r in got]
    assert raws == valid
    s = link.stats
    assert s.bytes_in == len(blob)
    assert s.crc_errors + s.unknown_frames >= 6 * 3
    assert link.mav.buf_len() == 0
    assert s.bytes_in == sum(map(len, raws)) + s.bytes_discarded


def test_signed_frames_accepted_and_bad_ones_rejected(transport):
    """With signing on: signed frames are accepted; an unsigned ARM_SETPOINT, a frame signed with the
    wrong key and a replayed frame are rejected and counted; an unsigned HEARTBEAT (allowed) passes."""
    kind, link, peer = transport
    link.close()  # reopen the same transport kind with signing: rebuild via a fresh pair
    peer.close()
    link, peer = make_transport(kind, signing=SigningConfig(KEY))
    try:
        good, unsigned, wrong = Packer(1, 1, KEY), Packer(1, 2), Packer(1, 3, bytes(32))
        sp = custom_messages()[1]
        hb = armlink.MAVLink_heartbeat_message(0, 8, 0, 0, 3, 3)
        f_good, f_hb = good.pack(sp), unsigned.pack(hb)
        stream = [f_good, unsigned.pack(sp), wrong.pack(sp), f_good, f_hb, good.pack(sp)]  # 4th: replay
        peer.write(b"".join(stream))
        got = drain_until_bytes(link, sum(map(len, stream)))
        f_good2 = stream[-1]
        assert [r.raw for r in got] == [f_good, f_hb, f_good2]
        assert got[0].msg._signed and not got[1].msg._signed
        s = link.stats
        assert (s.signature_rejects, s.unsigned_rejected, s.frames_in) == (2, 1, 3)
        sent = link.send(sp)
        assert sent.raw[2] & armlink.MAVLINK_IFLAG_SIGNED and len(sent.raw) == len(f_good)
    finally:
        link.close()
        peer.close()


def test_no_leaks_after_open_close_cycles(transport):
    """Opening and closing a link repeatedly (with traffic) leaves no fds or threads behind."""
    kind, link, peer = transport
    link.close()
    peer.close()
    fds, threads = open_fds(), live_threads()
    for _ in range(5):
        link, peer = make_transport(kind, heartbeat=True)
        peer.write(Packer().pack(custom_messages()[2]))
        assert recv_n(link, 1)
        link.close()
        peer.close()
    assert open_fds() == fds
    assert live_threads() <= threads
    with pytest.raises(LinkOperationError):
        link.send(custom_messages()[0])


def test_heartbeat_is_sent_at_1hz_and_is_up_follows_peer_heartbeats():
    """The link sends its HEARTBEAT from within recv() once per second; is_up() turns true on a peer's
    HEARTBEAT and false again when none was heard within max_age_s."""
    link, peer = make_transport("loop", heartbeat=True)
    try:
        assert not link.is_up()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.3:
            link.recv(timeout=0.05)
        wire = peer.read_until(3 * 21, timeout=1.0)
        hbs = armlink.MAVLink(None).parse_buffer(wire)
        assert [m.get_type() for m in hbs] == ["HEARTBEAT"] * 3
        assert hbs[0].type == armlink.MAV_TYPE_ONBOARD_CONTROLLER and hbs[0].get_srcComponent() == 191
        peer.write(Packer(1, 1).pack(armlink.MAVLink_heartbeat_message(0, 8, 0, 0, 3, 3)))
        assert recv_n(link, 1)[0].msg.get_type() == "HEARTBEAT"
        assert link.is_up() and link.is_up(peer=(1, 1)) and not link.is_up(peer=(1, 158))
        time.sleep(0.3)
        assert not link.is_up(max_age_s=0.2)
        assert link.peers[(1, 1)].heartbeat.autopilot == 8
    finally:
        link.close()
        peer.close()


def test_udp_listen_replies_to_last_sender():
    """udp://...?listen=1 drops frames until someone speaks (tx_dropped), then sends to the last sender."""
    srv = open_link("udp://127.0.0.1:0?listen=1", heartbeat=False).open()
    a, b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        msg = custom_messages()[2]
        assert not srv.send(msg).written and srv.stats.tx_dropped == 1
        for s in (a, b):
            s.bind(("127.0.0.1", 0))
            s.settimeout(2.0)
            s.sendto(Packer(1, 1).pack(msg), srv.address)
            assert recv_n(srv, 1)
            sent = srv.send(msg)
            assert s.recv(1000) == sent.raw
    finally:
        srv.close()
        a.close()
        b.close()


def test_a_udp_listen_link_answers_every_peer_it_heard_and_no_one_who_sent_only_junk():
    """Two ground stations on one listening operator link both get what the daemon sends (each its own
    ACK: before, the second one's HEARTBEATs took the first one's replies, and the first tool said "no
    COMMAND_ACK" for an arm that happened); a sender of junk alone is answered nothing."""
    srv = open_link("udp://127.0.0.1:0?listen=1", heartbeat=False).open()
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    try:
        msg = custom_messages()[2]
        for s in socks:
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.5)
        a, b, junk = socks
        a.sendto(Packer(255, 190).pack(msg), srv.address)
        b.sendto(Packer(255, 191).pack(msg), srv.address)
        junk.sendto(bytes(16), srv.address)
        assert len(recv_n(srv, 2)) == 2 and srv.recv(timeout=0.1) is None
        sent = srv.send(msg)
        assert a.recv(1000) == sent.raw and b.recv(1000) == sent.raw
        with pytest.raises(socket.timeout):
            junk.recv(1000)
    finally:
        srv.close()
        for s in socks:
            s.close()


def test_a_udp_client_link_hears_only_its_peer():
    """udp://HOST:PORT receives only HOST:PORT's datagrams: another local process sending from its own
    port (a forged button press on an unsigned arm link) is never delivered. (Base: the socket took
    datagrams from anyone, and five consistent forged transducer frames armed the rig.)"""
    peer, stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        peer.bind(("127.0.0.1", 0))
        peer.settimeout(2.0)
        link = open_link(f"udp://127.0.0.1:{peer.getsockname()[1]}", heartbeat=False).open()
        msg = custom_messages()[2]
        sent = link.send(msg)
        assert peer.recvfrom(1000) == (sent.raw, ("127.0.0.1", link.address[1]))
        stranger.sendto(Packer(1, 158).pack(msg), ("127.0.0.1", link.address[1]))
        peer.sendto(Packer(1, 1).pack(msg), ("127.0.0.1", link.address[1]))
        got = recv_n(link, 1)
        assert [r.msg.get_srcComponent() for r in got] == [1]
        assert link.recv(timeout=0.2) is None and link.stats.bytes_in == len(Packer(1, 1).pack(msg))
        link.close()
    finally:
        peer.close()
        stranger.close()


def test_a_udp_listen_port_in_use_is_refused_not_shared():
    """A second listener on a UDP port in use (another daemon, another user's process) gets a clear
    error at open() instead of sharing the port and taking the datagrams meant for the first, an
    operator's disarm among them. (Base: SO_REUSEADDR let both bind; the disarm went to the second.)"""
    first = open_link("udp://127.0.0.1:0?listen=1", heartbeat=False).open()
    try:
        second = open_link(f"udp://127.0.0.1:{first.address[1]}?listen=1", heartbeat=False)
        with pytest.raises(LinkInitializationError, match="cannot bind.*in use"):
            second.open()
    finally:
        first.close()


def test_a_udp_link_counts_the_datagrams_the_os_dropped():
    """A flood that overflows the receive buffer: the kernel's count of dropped datagrams (SO_RXQ_OVFL)
    reaches `os_drops`, what the daemon faults on while ACTIVE (an operator's disarm may be among them)."""
    srv = open_link("udp://127.0.0.1:0?listen=1", heartbeat=False).open()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        msg = Packer(1, 1).pack(custom_messages()[2])
        for _ in range(20000):   # far more than the default receive buffer holds, none read meanwhile
            s.sendto(msg, srv.address)
        while srv.recv(timeout=0.05) is not None:   # what the buffer held: queued before the drops
            pass
        assert srv.os_drops == 0
        s.sendto(msg, srv.address)   # the kernel gives its drop count with the next datagram queued
        assert recv_n(srv, 1)
        assert srv.os_drops > 10000, srv.os_drops
    finally:
        srv.close()
        s.close()


def test_tcp_client_reconnects_after_server_restart():
    """A TCP client link whose server goes away counts a link-down event, keeps returning None, and
    reconnects by itself when a server listens on the port again."""
    fds = open_fds()
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    srv.listen(1)
    link = open_link(f"tcp://127.0.0.1:{port}", heartbeat=False).open()
    conn, _ = srv.accept()
    conn.close()
    srv.close()
    for _ in range(10):
        assert link.recv(timeout=0.05) is None
    assert link.stats.link_down_events == 1 and not link.connected
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)
    srv.settimeout(10)
    deadline = time.monotonic() + 10
    while not link.connected and time.monotonic() < deadline:
        link.recv(timeout=0.05)
    conn, _ = srv.accept()
    frame = Packer(1, 1).pack(custom_messages()[0])
    conn.sendall(frame)
    assert recv_n(link, 1)[0].raw == frame
    assert (link.stats.link_down_events, link.stats.reconnects) == (1, 1)
    link.close()
    conn.close()
    srv.close()
    assert open_fds() == fds


def test_tcp_server_accepts_the_next_client():
    """tcp://...?listen=1 serves one client; when it leaves (link down) the next is accepted (reconnect)."""
    link = open_link("tcp://127.0.0.1:0?listen=1", heartbeat=False).open()
    try:
        for i in range(2):
            c = socket.create_connection(link.address)
            frame = Packer(1, 1).pack(custom_messages()[3])
            c.sendall(frame)
            assert recv_n(link, 1)[0].raw == frame
            c.close()
        for _ in range(5):
            link.recv(timeout=0.02)
        assert (link.stats.link_down_events, link.stats.reconnects) == (2, 1)
    finally:
        link.close()


def _serve_until(link, pred, timeout_s: float) -> list[Received]:
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not pred(got):
        rx = link.recv(timeout=0.05)
        if rx is not None:
            got.append(rx)
    return got


@pytest.fixture
def tcp_server():
    """A tcp://...?listen=1 link and connect(): a new client socket to it; all closed after the test."""
    link = open_link("tcp://127.0.0.1:0?listen=1", heartbeat=False).open()
    clients: list[socket.socket] = []

    def connect() -> socket.socket:
        clients.append(socket.create_connection(link.address))
        return clients[-1]

    yield link, connect
    for c in clients:
        c.close()
    link.close()


def test_tcp_server_a_silent_client_gives_way_to_one_waiting(tcp_server):
    """A stranger connects to tcp://...?listen=1 first and says nothing; the real peer connects behind it
    and sends heartbeats. After GIVE_WAY_S the stranger's connection is closed and the peer's frames
    arrive (a link-down event, then a reconnect). (Base: the silent client held the one slot for good,
    and the peer's frames were never read.)"""
    from armbridge.drivers.transports.tcp import GIVE_WAY_S

    link, connect = tcp_server
    stranger = connect()
    _serve_until(link, lambda got: False, 0.3)   # the link takes the stranger as its client
    peer = connect()
    beat = Packer(7, 190).pack(armlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    t0 = time.monotonic()
    got: list[Received] = []
    while time.monotonic() - t0 < GIVE_WAY_S + 2.0 and not got:
        try:
            peer.sendall(beat)
        except OSError:
            pass
        got = _serve_until(link, bool, 0.2)
    assert got and got[0].raw == beat, "the waiting peer was never served"
    assert time.monotonic() - t0 >= GIVE_WAY_S - 0.5   # not before the stranger had its chance
    stranger.settimeout(2)
    assert stranger.recv(1) == b""   # closed by the link
    assert (link.stats.link_down_events, link.stats.reconnects) == (1, 1)


def test_tcp_server_a_client_that_speaks_keeps_its_place(tcp_server):
    """A client that sends a frame every 0.2 s keeps the slot however long another waits to connect:
    only the first client's frames arrive over 1.5 x GIVE_WAY_S, and nothing went down."""
    from armbridge.drivers.transports.tcp import GIVE_WAY_S

    link, connect = tcp_server
    first = connect()
    _serve_until(link, lambda got: False, 0.2)
    second = connect()
    beats = {n: Packer(n, 190).pack(armlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)) for n in (1, 2)}
    senders = set()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.5 * GIVE_WAY_S:
        first.sendall(beats[1])
        second.sendall(beats[2])
        senders |= {rx.msg.get_srcSystem() for rx in _serve_until(link, lambda got: False, 0.2)}
    assert senders == {1}
    assert (link.stats.link_down_events, link.stats.reconnects) == (0, 0)


@pytest.mark.parametrize("url, fragment", [
    ("bogus://x", "unknown scheme"),
    ("udp://127.0.0.1", "HOST:PORT"),
    ("udp://127.0.0.1:99999", "out of range"),
    ("tcp://127.0.0.1:1?listen=maybe", "listen"),
    ("serial:///dev/ttyUSB0?baud=fast", "baud"),
    ("serial:///dev/ttyUSB0?bauds=9600", "unknown option"),
    ("/nonexistent/tty-armbridge", "cannot open"),
    ("serial://dev/ttyUSB0", "three slashes"),
    ("loop://", "loop://NAME"),
    ("fd://x", "fd://N"),
])
def test_bad_urls_and_missing_devices_raise_initialization_errors(url, fragment):
    """Malformed URLs and missing devices fail with a specific LinkInitializationError."""
    with pytest.raises(LinkInitializationError, match=fragment):
        open_link(url).open()


def test_url_forms_parse_to_the_documented_settings():
    """The URL grammar of each handler: paths, options and defaults end up where the docs say."""
    s = open_link("serial:///dev/ttyUSB0?baud=460800&by_id=/dev/serial/by-id/usb-X&low_latency=0")
    assert (s.path, s.baud, s.by_id, s._want_low_latency) == ("/dev/ttyUSB0", 460800, "/dev/serial/by-id/usb-X", False)
    b = open_link("/dev/pts/7")
    assert (type(b).__name__, b.path, b.baud, b.by_id) == ("SerialLink", "/dev/pts/7", 921600, None)
    u = open_link("udp://[::1]:14550?listen=1")
    assert (u.host, u.port, u.listen) == ("::1", 14550, True)
    t = open_link("tcp://localhost:5760")
    assert (t.host, t.port, t.listen) == ("localhost", 5760, False)


def test_signing_key_file_with_wide_mode_is_refused(tmp_path):
    """A key file readable by group/others is refused, naming the file and its mode."""
    p = tmp_path / "key"
    p.write_bytes(KEY)
    os.chmod(p, 0o644)
    with pytest.raises(LinkInitializationError, match=rf"{p}.*0644"):
        open_link("loop://keytest", signing=str(p))


def _frame(msg_id: int, payload: bytes, seq: int = 7) -> bytes:
    cls = armlink.mavlink_map[msg_id]
    body = payload.rstrip(b"\x00") or payload[:1]   # MAVLink 2 trailing-zero truncation
    header = bytes([0xFD, len(body), 0, 0, seq, 3, 4, msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16])
    crc = armlink.x25crc(header[1:] + body)
    crc.accumulate(bytes([cls.crc_extra]))
    return header + body + crc.crc.to_bytes(2, "little")


def _snapshot(m) -> dict:
    h = m.get_header()
    return {"type": m.get_type(), "fields": {n: repr(getattr(m, n)) for n in m.get_fieldnames()},
            "header": (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem, h.srcComponent),
            "msgbuf": bytes(m.get_msgbuf()), "payload": bytes(m.get_payload()), "crc": m.get_crc(),
            "signed": m._signed, "attrs": sorted(vars(m))}


def test_fast_decoder_matches_the_generated_decoder_for_every_message():
    """The link's codec decodes every message of the dialect (random payloads, truncated trailing zeros)
    to exactly what the generated pymavlink decoder produces, alone and in a concatenated stream."""
    import random
    from armbridge.drivers.signing import ArmlinkMAVLink
    rng = random.Random(44)
    frames = []
    for msg_id in sorted(armlink.mavlink_map):
        size = armlink.mavlink_map[msg_id].unpacker.size
        for zeros in (0, size // 3):
            payload = bytes(rng.randrange(256) for _ in range(size - zeros)) + bytes(zeros)
            f = _frame(msg_id, payload, seq=len(frames) % 256)
            frames.append(f)
            want = armlink.MAVLink(None).decode(bytearray(f))
            got = ArmlinkMAVLink(None).decode(bytearray(f))
            assert _snapshot(got) == _snapshot(want), armlink.mavlink_map[msg_id].msgname
    stream = b"".join(frames)
    ref = armlink.MAVLink(None)
    ref.robust_parsing = True
    want = [_snapshot(m) for m in ref.parse_buffer(stream)]
    got = [_snapshot(m) for m in ArmlinkMAVLink(None).parse_buffer(stream)]
    assert len(got) == len(frames) and got == want


def test_selftest_command_passes():
    """`armbridge selftest` (PTY pair, one link per side, every armlink message both ways) exits 0."""
    import subprocess
    import sys
    from pathlib import Path
    for extra in ([], ["--signed"]):
        r = subprocess.run([str(Path(sys.executable).with_name("armbridge")), "selftest", *extra],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "selftest passed" in r.stdout and r.stdout.count(" ok") == 8


def test_random_bytes_never_raise_and_are_accounted_for():
    """120 KiB of random bytes with valid frames sprinkled in, fed in random-sized reads: recv() never
    raises, the byte accounting identity holds, and the valid frames not hit by a false start byte's
    bogus length are still decoded (each one at most delayed)."""
    import random
    rng = random.Random(7)
    link, peer = make_transport("loop")
    try:
        fw = Packer(1, 1)
        msgs = custom_messages()
        blob, valid = bytearray(), []
        for i in range(400):
            blob += rng.randbytes(rng.randrange(0, 600))
            f = fw.pack(msgs[i % 4])
            valid.append(f)
            blob += f
        blob += b"".join(fw.pack(msgs[0]) for _ in range(5))  # settle the parser
        got = []
        i = 0
        while i < len(blob):
            n = rng.randrange(1, 2000)
            peer.write(bytes(blob[i:i + n]))
            i = min(i + n, len(blob))
            got += drain_until_bytes(link, i)
        s = link.stats
        assert s.bytes_in == len(blob)
        assert s.bytes_in == sum(len(r.raw) for r in got) + s.bytes_discarded + link.mav.buf_len()
        raws = {r.raw for r in got}
        assert sum(f in raws for f in valid) >= 0.9 * len(valid)
        assert all(isinstance(r.msg, armlink.MAVLink_message) for r in got)
    finally:
        link.close()
        peer.close()


def test_unpackable_message_is_a_value_error_and_sends_nothing():
    """A message whose field does not fit its wire type is the caller's error (ValueError), nothing is
    written and the sequence number is not used up."""
    link, peer = make_transport("loop")
    try:
        bad = armlink.MAVLink_arm_setpoint_message(0, 0, [0.0] * 6, -1, 0, 1, 1)   # seq is uint32
        with pytest.raises(ValueError, match="cannot pack ARM_SETPOINT"):
            link.send(bad)
        assert (link.stats.frames_out, link.stats.bytes_out) == (0, 0)
        assert link.send(custom_messages()[1]).raw[4] == 0
    finally:
        link.close()
        peer.close()


def test_heartbeat_factory_and_send_from_another_thread():
    """heartbeat=callable sends the callable's HEARTBEAT; send() from a second thread while the first is
    blocked in recv() delivers every frame intact."""
    import threading
    hb = armlink.MAVLink_heartbeat_message(armlink.MAV_TYPE_GENERIC, armlink.MAV_AUTOPILOT_INVALID,
                                           armlink.MAV_MODE_FLAG_SAFETY_ARMED, 1, armlink.MAV_STATE_ACTIVE, 3)
    link, peer = make_transport("loop", heartbeat=lambda: hb, source_component=1)
    try:
        stop = threading.Event()
        wire = bytearray()

        def reader():
            while not stop.is_set():
                link.recv(timeout=0.05)

        def drain_peer():  # a real peer reads as it goes; a Unix socket holds only ~200 small writes
            while not stop.is_set():
                wire.extend(peer.read_until(1, timeout=0.05))

        threads = [threading.Thread(target=reader), threading.Thread(target=drain_peer)]
        for t in threads:
            t.start()
        sent = [link.send(custom_messages()[i % 4]) for i in range(200)]
        total = sum(len(s.raw) for s in sent) + 21
        deadline = time.monotonic() + 5
        while len(wire) < total and time.monotonic() < deadline:
            time.sleep(0.01)
        stop.set()
        for t in threads:
            t.join(5)
        assert all(s.written for s in sent) and link.stats.link_down_events == 0
        msgs = armlink.MAVLink(None).parse_buffer(wire)
        assert msgs[0].get_type() == "HEARTBEAT" and msgs[0].base_mode == armlink.MAV_MODE_FLAG_SAFETY_ARMED
        data = [m for m in msgs if m.get_type() != "HEARTBEAT"]
        assert [bytes(m.get_msgbuf()) for m in data] == [s.raw for s in sent]
    finally:
        link.close()
        peer.close()
