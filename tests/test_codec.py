"""The codec fast path (armbridge.drivers.codec) against the generated pymavlink code: byte-identical frames."""

from __future__ import annotations

import random

import pytest

from armbridge.drivers import armlink as al
from armbridge.drivers import codec


def _frame(msg_id: int, payload: bytes, seq: int = 0) -> bytes:
    cls = al.mavlink_map[msg_id]
    body = payload.rstrip(b"\x00") or payload[:1]
    header = bytes([0xFD, len(body), 0, 0, seq, 1, 1, msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16])
    crc = al.x25crc(header[1:] + body)
    crc.accumulate(bytes([cls.crc_extra]))
    return header + body + crc.crc.to_bytes(2, "little")


def _messages(seed: int):
    """Every dialect message three times: all-zero payload, random payload, random with zero tail."""
    rng = random.Random(seed)
    for msg_id, cls in sorted(al.mavlink_map.items()):
        size = cls.unpacker.size
        for payload in (bytes(size), rng.randbytes(size), rng.randbytes(size // 2) + bytes(size - size // 2)):
            yield al.MAVLink(None).decode(bytearray(_frame(msg_id, payload)))


def _state(m) -> tuple:
    h = m.get_header()
    return (bytes(m.get_msgbuf()), bytes(m.get_payload()), m.get_crc(),
            (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem, h.srcComponent))


def test_pack_is_byte_identical_to_the_generated_pack_for_every_message():
    """For every message of the dialect (random field values, all-zero payloads that MAVLink 2 truncates
    to one byte, several sequence numbers and source ids), codec.pack returns the bytes msg.pack
    returns and leaves the message with the same header, buffer, payload and CRC."""
    fast_types = 0
    for k, msg in enumerate(_messages(11)):
        mav = al.MAVLink(None, 1 + k % 250, k % 256)
        mav.seq = (k * 37) % 256
        want = msg.pack(mav)
        want_state = _state(msg)
        got = codec.pack(msg, mav)
        assert type(got) is bytes and got == want, msg.get_type()
        assert _state(msg) == want_state, msg.get_type()
        fast_types += codec._pack_plans.get(type(msg)) is not None
    # the fast path really ran for the dialect's numeric messages (char fields go to pack())
    assert fast_types >= 3 * 150


def test_pack_falls_back_to_the_generated_code_when_signing():
    """With signing on the fast path steps aside: the frame is the generated, signed one."""
    mav = al.MAVLink(None, 1, 1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = 1000
    msg = al.MAVLink_arm_setpoint_message(1, 2, [0.1] * 6, 3, 4, 1, 1)
    frame = codec.pack(msg, mav)
    assert frame[2] & al.MAVLINK_IFLAG_SIGNED and len(frame) == 12 + frame[1] + 13
    ref = al.MAVLink(None)
    ref.signing.secret_key = bytes(range(32))
    assert ref.decode(bytearray(frame)).get_type() == "ARM_SETPOINT"


@pytest.mark.parametrize("parser", [codec.FastMAVLink, al.MAVLink])
def test_packed_stream_decodes_back_to_the_same_fields(parser):
    """A stream of fast-packed frames decodes (fast parser and generated parser alike) to messages whose
    fields equal what was packed (compared by repr: random payloads contain NaNs)."""
    mav = al.MAVLink(None, 1, 1)
    sent = []
    for k, msg in enumerate(_messages(12)):
        mav.seq = k % 256
        sent.append((msg.get_type(), repr(msg.to_dict()), codec.pack(msg, mav)))
    p = parser(None)
    p.robust_parsing = True
    got = p.parse_buffer(b"".join(f for _, _, f in sent))
    assert [m.get_type() for m in got] == [t for t, _, _ in sent]
    assert [repr(m.to_dict()) for m in got] == [d for _, d, _ in sent]


def test_parse_header_reads_what_the_generated_decoder_reads():
    """parse_header gives, for MAVLink 1, 2 and signed 2 frames of every kind of message, the fields the
    generated decoder puts in MAVLink_header and the frame's whole length; parse_signature the link id
    and timestamp the frame was signed with. None where there is no header (yet)."""
    rng = random.Random(13)
    key = bytes(range(32))
    seen = set()
    for k, msg in enumerate(_messages(14)):
        mav = al.MAVLink(None, 1 + k % 250, k % 256)
        mav.seq = (k * 37) % 256
        version = (1, 2, 2)[k % 3]
        if version == 1 and msg.get_msgId() > 255:
            continue  # MAVLink 1 has 8-bit ids
        signed = k % 3 == 2
        if signed:
            mav.signing.secret_key, mav.signing.sign_outgoing = key, True
            mav.signing.link_id, mav.signing.timestamp = k % 256, rng.randrange(1, 2**47)
        frame = bytearray(msg.pack(mav, force_mavlink1=version == 1))
        ref = al.MAVLink(None)
        ref.signing.secret_key = key if signed else None
        want = ref.decode(bytearray(frame)).get_header()
        h = codec.parse_header(bytes(3) + frame, 3)
        assert h is not None and h == codec.parse_header(frame)
        assert (h.msgid, h.incompat_flags, h.compat_flags, h.length, h.seq, h.sysid, h.compid) == \
            (want.msgId, want.incompat_flags, want.compat_flags, want.mlen, want.seq, want.srcSystem,
             want.srcComponent), msg.get_type()
        assert h.frame_len == len(frame) and h.signed is signed and h.source == (mav.srcSystem, mav.srcComponent)
        assert h.magic == (al.PROTOCOL_MARKER_V1 if version == 1 else al.PROTOCOL_MARKER_V2)
        sig = codec.parse_signature(frame)
        if signed:
            assert (sig.link_id, sig.timestamp, sig.signature) == (k % 256, mav.signing.timestamp - 1,
                                                                    bytes(frame[-6:]))
        else:
            assert sig is None
        assert codec.parse_header(frame[:6 if version == 2 else 5]) is None  # header not all there yet
        seen.add((version, signed))
    assert seen == {(1, False), (2, False), (2, True)}
    assert codec.parse_header(b"\x55" * 20) is None and codec.parse_header(b"") is None
    assert codec.parse_signature(frame[:-1]) is None  # not one whole frame


def test_parse_headers_is_parse_header_for_many_frames():
    """The vectorised reader gives, frame for frame, what parse_header gives (MAVLink 1, 2, signed), and a
    magic that is neither start marker where the offset points at noise."""
    np = pytest.importorskip("numpy")
    frames = []
    for k, msg in enumerate(m for m in _messages(15) if m.get_msgId() <= 255):
        mav = al.MAVLink(None, 1 + k % 250, k % 256)
        mav.seq = k % 256
        if k % 3 == 2:
            mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = bytes(32), True, 7
        frames.append(msg.pack(mav, force_mavlink1=k % 3 == 0))
    frames.append(b"\x55" * 12)  # noise
    lens = np.array([len(f) for f in frames])
    offsets = np.concatenate([[0], np.cumsum(lens)[:-1]])
    blob = np.frombuffer(b"".join(frames) + bytes(16), np.uint8)
    hs = codec.parse_headers(blob, offsets)
    for k, f in enumerate(frames[:-1]):
        assert tuple(int(a[k]) for a in hs) == codec.parse_header(f), k
    assert int(hs.magic[-1]) not in (codec.V1, codec.V2)
    assert {int(m) for m in hs.magic[:-1]} == {codec.V1, codec.V2} and hs.incompat_flags.any()
