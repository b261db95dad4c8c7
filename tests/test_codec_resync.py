"""The host codec's resync on damaged streams, frame for frame against pymavlink's generated parser.

The simulator and the scripted test host parse with the generated code (firmware_sim/wire.py), the host
with its own fast codec (drivers/codec.py, under every link as armbridge.drivers.signing.ArmlinkMAVLink). This is
the test that ties the two: on streams with garbage between frames, truncated frames, flipped bytes,
false start markers, MAVLink 1 and 2, signed frames, read in arbitrary pieces, the host codec yields
exactly what the generated parser (robust_parsing) decides, position by position, with one intended
difference, its resync rule (docs/interfaces.md, "Host/simulator boundary"):

* a candidate frame that is rejected (bad CRC, bad length, unknown incompat flags, or a message id the
  dialect lacks, whose CRC cannot be checked) is not a frame: the host drops its start byte only and
  rescans the bytes after it; the generated parser skips every byte its length byte claimed (an unknown
  id comes back as MAVLink_unknown), so a false start marker in noise, or a truncated frame, swallows
  the valid frames behind it.

Everything else is the same: what a frame is at a given position (both call the generated decode, or
the host's fast path, which must agree with it field for field), CRC-failing frames dropped by both,
noise runs, and a signed frame decoded without a key (its signature is the signing layer's business,
tests/test_signing*.py), even with a flipped byte in its signature block (the CRC does not cover it).
"""

from __future__ import annotations

from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from armbridge.drivers import armlink as al
from armbridge.drivers import codec
from armbridge.drivers.signing import ArmlinkMAVLink
from tests.test_fuzz import FLUSH, any_message, assert_same_message, split

KEY = bytes(range(32))
# Derandomized (every run tries the same inputs, as tests/test_fuzz.py), no shrinking (a failure reports
# the example as drawn, in seconds, instead of minutes of shrinking on a loaded machine).
_SETTINGS = settings(max_examples=80, deadline=None, derandomize=True, database=None,
                     phases=[Phase.explicit, Phase.generate],
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
_V1_TYPES = [c for c in al.mavlink_map.values() if c.id < 256]  # MAVLink 1 has one byte of message id

FRAME, BROKEN, NOISE = "frame", "broken", "noise"


def _generated() -> al.MAVLink:
    ref = al.MAVLink(None)
    ref.robust_parsing = True
    return ref


def _entry(m, offset: int) -> tuple:
    """(kind, offset, bytes, message) of one item the generated parser yielded."""
    if isinstance(m, al.MAVLink_unknown):
        return BROKEN, offset, bytes(m.data), m
    if isinstance(m, al.MAVLink_bad_data):
        return NOISE if m.reason == "Bad prefix" else BROKEN, offset, bytes(m.data), m
    return FRAME, offset, bytes(m.get_msgbuf()), m


def walk(stream: bytes, rescan: bool) -> tuple[list, int]:
    """[(kind, offset, bytes, message)] of the stream per the generated parser, and the offset where it
    stops for want of bytes. rescan=True: after a broken candidate, resume at the byte after its start
    (the host's rule); False: after every byte it claimed (what the generated parser itself does)."""
    out, i = [], 0
    while i < len(stream):
        m = _generated().parse_char(stream[i:])  # what a fresh generated parser makes of this position
        if m is None:
            break
        out.append(_entry(m, i))
        kind, _, raw, _ = out[-1]
        i += 1 if kind == BROKEN and rescan else len(raw)
    return out, i


def plain_walk(stream: bytes) -> list:
    """The same list from one generated parser's parse_buffer over the whole stream."""
    out, i = [], 0
    for m in _generated().parse_buffer(stream) or []:
        out.append(_entry(m, i))
        i += len(out[-1][2])
    return out


def host_walk(parser, chunks: list[bytes]) -> tuple[list, int]:
    """The same list from the host codec's parse_buffer, fed `chunks` one read at a time (adjacent noise
    items merged: a read boundary may split a run), and the number of bytes left buffered."""
    out, i = [], 0
    for chunk in chunks:
        for m in parser.parse_buffer(chunk) or []:
            kind = getattr(m, "_kind", None)
            if kind is None:
                raw = bytes(m.get_msgbuf())
                out.append((FRAME, i, raw, m))
                i += len(raw)
            elif kind == codec.KIND_NOISE:
                raw = bytes(m.data)
                if out and out[-1][0] == NOISE and out[-1][1] + len(out[-1][2]) == i:
                    out[-1] = (NOISE, out[-1][1], out[-1][2] + raw, None)
                else:
                    out.append((NOISE, i, raw, m))
                i += len(raw)
            else:
                assert kind in (codec.KIND_FRAME, codec.KIND_UNKNOWN), kind  # no key: no signature verdicts
                out.append((BROKEN, i, bytes(m.data), m))
                i += 1
    return out, len(parser.buf) - parser.buf_index


# --- damaged streams ---------------------------------------------------------------------------------

@st.composite
def false_start(draw) -> bytes:
    """Noise that looks like the start of a frame: a start marker, a length byte, flags, a few bytes."""
    magic = draw(st.sampled_from([0xFD, 0xFE]))
    head = bytes([magic, draw(st.integers(0, 255)), draw(st.sampled_from([0, 1, draw(st.integers(0, 255))]))])
    return head + draw(st.binary(max_size=12))


@st.composite
def mixed_damaged_stream(draw):
    """(stream, [(offset, packed bytes, how)]): frames (MAVLink 2, MAVLink 2 signed, MAVLink 1) with
    garbage and false starts between them, some flipped, overwritten, truncated."""
    mav = al.MAVLink(None, draw(st.integers(0, 255)), draw(st.integers(0, 255)))
    mav.seq = draw(st.integers(0, 255))
    mav.signing.secret_key, mav.signing.link_id = KEY, 3
    mav.signing.timestamp = draw(st.integers(0, 2**40))
    parts, items, at = [], [], 0
    for _ in range(draw(st.integers(1, 8))):
        for _ in range(draw(st.integers(0, 2))):
            junk = draw(st.one_of(st.binary(min_size=1, max_size=60), false_start()))
            parts.append(junk)
            at += len(junk)
        version = draw(st.sampled_from(["v2", "v2", "signed", "v1"]))
        msg = draw(any_message(_V1_TYPES)) if version == "v1" else draw(any_message())
        mav.signing.sign_outgoing = version == "signed"
        raw = bytes(msg.pack(mav, force_mavlink1=version == "v1"))
        mav.seq = (mav.seq + 1) % 256
        how = draw(st.sampled_from([None, None, "flip", "byte", "truncate"]))
        bad = bytearray(raw)
        if how == "flip":
            bit = draw(st.integers(0, 8 * len(raw) - 1))
            bad[bit // 8] ^= 1 << bit % 8
        elif how == "byte":
            k = draw(st.integers(0, len(raw) - 1))
            bad[k] = draw(st.integers(0, 255).filter(lambda v, k=k: v != raw[k]))
        elif how == "truncate":
            bad = bad[: draw(st.integers(1, len(raw) - 1))]
        items.append((at, raw, how, bytes(bad)))
        parts.append(bytes(bad))
        at += len(bad)
    return b"".join(parts), items


def _in_signature(raw: bytes, bad: bytes) -> bool:
    """The damage is all inside a MAVLink 2 signature block (which the CRC does not cover): bytes
    changed there, or the frame cut short there (the bytes after it then complete the block)."""
    signed = raw[0] == 0xFD and raw[2] & al.MAVLINK_IFLAG_SIGNED
    n = len(raw) - al.MAVLINK_SIGNATURE_BLOCK_LEN
    return bool(signed) and len(bad) >= n and bad[:n] == raw[:n]


@_SETTINGS
@given(case=mixed_damaged_stream(), cuts=st.lists(st.integers(0, 5000), max_size=6),
       parser_cls=st.sampled_from([codec.FastMAVLink, ArmlinkMAVLink]))
def test_host_resync_matches_the_generated_parser_frame_for_frame(case, cuts, parser_cls):
    """Frame for frame: the host codec's frames, broken candidates and noise runs are exactly those of
    the generated parser with the host's resync rule (rescan after a broken candidate), at the same
    offsets with the same bytes and fields, whatever the read boundaries; both stop at the same byte."""
    stream, _ = case
    want, want_end = walk(stream, rescan=True)
    got, left = host_walk(parser_cls(None), split(stream, cuts))
    assert [(k, i, raw) for k, i, raw, _ in got] == [(k, i, raw) for k, i, raw, _ in want]
    assert left == len(stream) - want_end
    for kind, _, raw, m in got:
        if kind == FRAME:  # the fast path's fields, against the generated decode of the same bytes
            assert_same_message(m, raw)


@_SETTINGS
@given(case=mixed_damaged_stream())
def test_intended_differences_from_the_plain_generated_parser(case):
    """Against the generated parser as it is (no rescan): every frame it yields the host yields too,
    unless it overlaps one only the host found, and each frame only the host found starts inside a
    candidate the generated parser skipped whole. Intact frames all arrive at the host (short of a
    CRC-16 collision in damaged bytes swallowing one), damaged ones never (at their offset), except
    damage confined to a signature block, which the CRC does not cover: such a frame is delivered."""
    stream, items = case
    stream += FLUSH  # noise longer than any frame: completes a candidate still waiting at the end
    host, _ = host_walk(codec.FastMAVLink(None), [stream])
    plain = plain_walk(stream)
    # the position-by-position walk above is the generated parser: without the rescan it is parse_buffer
    assert [(k, i, raw) for k, i, raw, _ in plain] == [(k, i, raw) for k, i, raw, _ in walk(stream, False)[0]]
    host_frames = {(i, raw) for k, i, raw, _ in host if k == FRAME}
    plain_frames = {(i, raw) for k, i, raw, _ in plain if k == FRAME}
    host_only = host_frames - plain_frames
    skipped = [(i, i + len(raw)) for k, i, raw, _ in plain if k == BROKEN]
    for i, raw in host_only:
        assert any(a < i < b for a, b in skipped), f"host-only frame at {i} outside a skipped candidate"

    def overlapped(i: int, n: int, by: set) -> bool:
        return any(j < i + n and i < j + len(r) for j, r in by if (j, len(r)) != (i, n))

    for i, raw in plain_frames - host_frames:
        assert overlapped(i, len(raw), host_only), f"frame at {i} yielded by the generated parser only"
    for at, raw, how, bad in items:
        if how is None or how != "truncate" and _in_signature(raw, bad):
            assert (at, bad) in host_frames or overlapped(at, len(bad), host_frames), f"intact frame at {at} lost"
        elif _in_signature(raw, bad):  # cut in its signature: the bytes after it complete the block
            assert any(i == at for i, _ in host_frames) or overlapped(at, len(bad), host_frames), \
                f"frame at {at} lost"
        else:
            assert not any(i == at for i, _ in host_frames | plain_frames), f"damaged frame at {at} delivered"


def test_a_false_start_marker_swallows_the_next_frame_only_in_the_generated_parser():
    """The difference in one example: noise holding 0xFD with a length byte that reaches into the next
    (valid) frame. The generated parser skips all claimed bytes, losing the frame; the host rescans."""
    mav = al.MAVLink(None, 1, 1)
    frame = bytes(al.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav))
    stream = b"\x01\xfd\x20\x00\x02" + frame + bytes(40)  # claims 0x20 + 12 bytes: through the heartbeat
    plain = [m for m in _generated().parse_buffer(stream) or [] if _entry(m, 0)[0] == FRAME]
    host = [m for m in codec.FastMAVLink(None).parse_buffer(stream) or [] if getattr(m, "_kind", None) is None]
    assert plain == [] and [bytes(m.get_msgbuf()) for m in host] == [frame]
    assert [raw for k, _, raw, _ in walk(stream, rescan=True)[0] if k == FRAME] == [frame]
