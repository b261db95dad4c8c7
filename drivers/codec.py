"""A fast path through the generated armlink codec: framing, decoding and encoding of MAVLink 2.

pymavlink's generic framing, decode and pack cost ~25 µs per frame each in pure Python: most of a 1 kHz
loop's budget on a small CPU, and most of the simulator's time per lockstep period. This module does the
same work with bytes.find/slicing, precomputed per-message plans and fastcrc (a pymavlink dependency),
and falls back to the generated code for everything it does not handle (signed frames, a signing key
set, MAVLink 1, unknown ids, char fields on encode). tests/test_codec.py and
tests/test_link_conformance.py check that both give byte-identical frames and identical messages for
every message of the dialect; tests/test_codec_resync.py that its resync on damaged streams yields
frame for frame what the generated parser does, but for its one intended difference (a broken candidate
frame is rescanned from the byte after its start marker).

It is the host's codec (armbridge.drivers.signing.ArmlinkMAVLink builds on `FastMAVLink`, under every link). The
firmware simulator and its scripted test host deliberately use the generated code instead
(firmware_sim/wire.py), so a bug here cannot hide behind the same bug on the other side
(docs/interfaces.md, "Host/simulator boundary"). Signature policy is not here either: it is separate
on each side (drivers/signing.py, firmware_sim/signing.py).

    mav = FastMAVLink(None, srcSystem, srcComponent)
    msgs = mav.parse_buffer(data)     # messages and tagged MAVLink_bad_data (m._kind: KIND_*)
    frame = pack(msg, mav)            # == msg.pack(mav), bytes
    h = parse_header(raw)             # FrameHeader(magic, length, ..., sysid, compid, msgid) or None
    hs = parse_headers(blob, offsets) # the same for many frames at once, one numpy array per field
    s = parse_signature(raw)          # FrameSignature(link_id, timestamp, signature) of a signed frame

`parse_header` is the one reader of a frame's header bytes on the host: the framing here, the link's
log lines, the signature check, replay and the tools that read recorded raw frames (`parse_headers`, many
at once) all go through it.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from armbridge.drivers import armlink

# Kinds of rejected input, attached as `_kind` to the MAVLink_bad_data the codec returns.
KIND_NOISE = "noise"          # bytes before any start marker
KIND_FRAME = "frame"          # bad CRC, bad length, bad flags: not a frame after all
KIND_UNKNOWN = "unknown"      # a message id the dialect does not know (its CRC cannot be checked)
KIND_SIGNATURE = "signature"  # signed, but the signature is wrong or the timestamp is a replay
KIND_UNSIGNED = "unsigned"    # unsigned, and this message type must be signed

_crc = armlink.mcrf4xx  # fastcrc (a pymavlink dependency); None -> generated decode only
_plans: dict[int, tuple | None] = {}
_MISSING = object()


# --- the frame header --------------------------------------------------------------------------------
V1, V2 = armlink.PROTOCOL_MARKER_V1, armlink.PROTOCOL_MARKER_V2
_V1_MARK, _V2_MARK = bytes([V1]), bytes([V2])
_SIGNED = armlink.MAVLINK_IFLAG_SIGNED
CRC_LEN = 2
SIGNATURE_LEN = armlink.MAVLINK_SIGNATURE_BLOCK_LEN  # link id (1), timestamp (6), signature (6)
_V2_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bit)
_V1_HEADER = struct.Struct("<BBBBBB")     # magic, len, seq, sysid, compid, msgid
_SIGNATURE = struct.Struct("<BIH6s")      # link id, timestamp (48 bit, 10 us units), signature
# bytes around the payload: header + CRC, and with the signature block (MAVLink 2 only)
_V1_OVERHEAD = _V1_HEADER.size + CRC_LEN
_V2_OVERHEAD = _V2_HEADER.size + CRC_LEN
_V2_SIGNED_OVERHEAD = _V2_OVERHEAD + SIGNATURE_LEN
_unpack_v2, _unpack_v1 = _V2_HEADER.unpack_from, _V1_HEADER.unpack_from
_new_header = tuple.__new__  # a NamedTuple without its Python-level __new__: parse_header runs per frame
#: What pymavlink's parser waits for before it looks at a header (its state after a reset).
_EXPECT_ANY = armlink.HEADER_LEN_V1 + 2


class FrameHeader(NamedTuple):
    """The header of one MAVLink 1 or 2 frame, by its fields' wire names (MAVLink 1: no flags), and the
    length of the whole frame it announces."""

    magic: int            # V2 (0xFD) or V1 (0xFE)
    length: int           # payload bytes
    incompat_flags: int
    compat_flags: int
    seq: int
    sysid: int
    compid: int
    msgid: int
    frame_len: int        # bytes of the whole frame: header, payload, CRC and signature block

    @property
    def signed(self) -> bool:
        """The frame carries a MAVLink 2 signature block (not: the signature is right)."""
        return bool(self.incompat_flags & _SIGNED)

    @property
    def source(self) -> tuple[int, int]:
        """(sysid, compid) of the sender, as armbridge.drivers.names spells components."""
        return self.sysid, self.compid


def parse_header(buf, offset: int = 0) -> FrameHeader | None:
    """The header of the frame that starts at `buf[offset]`; None when no start marker is there or the
    header is not all there yet. Nothing else is checked (length, flags, CRC: that is decoding)."""
    n = len(buf) - offset
    if n >= _V2_HEADER.size and buf[offset] == V2:
        m, mlen, incompat, compat, seq, sysid, compid, lo, hi = _unpack_v2(buf, offset)
        return _new_header(FrameHeader, (m, mlen, incompat, compat, seq, sysid, compid, lo | hi << 16,
                                         mlen + (_V2_SIGNED_OVERHEAD if incompat & _SIGNED else _V2_OVERHEAD)))
    if n >= _V1_HEADER.size and buf[offset] == V1:
        m, mlen, seq, sysid, compid, msgid = _unpack_v1(buf, offset)
        return _new_header(FrameHeader, (m, mlen, 0, 0, seq, sysid, compid, msgid, mlen + _V1_OVERHEAD))
    return None


def parse_headers(blob, offsets) -> FrameHeader:
    """`parse_header` of many frames at once, for the offline tools that read a recording's raw frames:
    `blob` the bytes (a numpy uint8 array, readable a whole MAVLink 2 header past every offset: pad it),
    `offsets` where each frame starts. A FrameHeader of int64 arrays, one element per offset; where no
    start marker is, `magic` is neither V1 nor V2 and the other fields mean nothing."""
    import numpy as np

    def at(k):
        return blob[offsets + k].astype(np.int64)

    magic, length = at(0), at(1)
    v1 = magic == V1
    incompat = np.where(v1, 0, at(2))
    compat = np.where(v1, 0, at(3))
    seq, sysid, compid = np.where(v1, at(2), at(4)), np.where(v1, at(3), at(5)), np.where(v1, at(4), at(6))
    msgid = np.where(v1, at(5), at(7) | at(8) << 8 | at(9) << 16)
    overhead = np.where(v1, _V1_OVERHEAD, np.where(incompat & _SIGNED, _V2_SIGNED_OVERHEAD, _V2_OVERHEAD))
    return FrameHeader(magic, length, incompat, compat, seq, sysid, compid, msgid, length + overhead)


class FrameSignature(NamedTuple):
    """The signature block at the end of a signed MAVLink 2 frame."""

    link_id: int
    timestamp: int        # 10 us units since 2015-01-01 (armbridge.drivers.signing.signing_timestamp_now)
    signature: bytes      # 6 bytes: the first 6 of sha256(key + the frame up to this field)


def parse_signature(frame) -> FrameSignature | None:
    """The signature block of a whole signed MAVLink 2 frame; None for anything else (unsigned, MAVLink
    1, not one whole frame)."""
    h = parse_header(frame)
    if h is None or not h.signed or len(frame) != h.frame_len:
        return None
    link_id, tlow, thigh, signature = _SIGNATURE.unpack_from(frame, len(frame) - SIGNATURE_LEN)
    return FrameSignature(link_id, tlow | thigh << 32, signature)


def _plan(msg_id: int):
    """Per message type: class, unpacker, size, field extraction plan, crc_extra byte (cached)."""
    try:
        return _plans[msg_id]
    except KeyError:
        pass
    msgtype = armlink.mavlink_map.get(msg_id)
    if msgtype is None:
        _plans[msg_id] = None
        return None
    unpacker = msgtype.unpacker
    zero = unpacker.unpack(bytes(unpacker.size))
    fields = []
    for order in msgtype.orders:
        length = msgtype.lengths[order]
        tip = sum(msgtype.lengths[:order])
        if isinstance(zero[tip], bytes):
            fields.append((tip, -1))          # char array: one bytes value, NULs stripped
        elif length == 1:
            fields.append((tip, 0))
        else:
            fields.append((tip, tip + length))
    # decode() copies the attributes a freshly constructed message has and fills the fields with a small
    # generated function, instead of running the generated constructor (a third of the decode time).
    exprs = []
    for name, (a, b) in zip(msgtype.fieldnames, fields):
        value = f"t[{a}]" if b == 0 else f"t[{a}].rstrip(b'\\x00')" if b < 0 else f"list(t[{a}:{b}])"
        exprs.append(f"{name!r}: {value}")
    fill = eval(f"lambda t: {{{', '.join(exprs)}}}")  # built from the dialect's own field table
    # Char fields get converted by the constructors (bytes -> str, with a raw copy): those types keep them.
    template = None if any(b < 0 for _, b in fields) else msgtype(*fill(zero).values()).__dict__
    plan = (msgtype, unpacker, unpacker.size, fill, bytes([msgtype.crc_extra]), template)
    _plans[msg_id] = plan
    return plan


_Header = armlink.MAVLink_header
_new = object.__new__


def _header(msg_id: int, compat: int, mlen: int, seq: int, sysid: int, compid: int) -> armlink.MAVLink_header:
    """An unsigned v2 MAVLink_header with exactly the attributes its constructor sets, built without
    running the constructor (a third of a small frame's decode time)."""
    h = _new(_Header)
    h.__dict__ = {"mlen": mlen, "seq": seq, "srcSystem": sysid, "srcComponent": compid, "msgId": msg_id,
                  "incompat_flags": 0, "compat_flags": compat}
    return h


# --- encoding ----------------------------------------------------------------------------------------
_pack_plans: dict[type, tuple | None] = {}


def _pack_plan(msgtype: type):
    """Per message class: a function building the full-size payload from a message, and the id and
    crc_extra byte; None for classes this encoder leaves to the generated code (char fields)."""
    if any(t == "char" for t in msgtype.fieldtypes):
        _pack_plans[msgtype] = None
        return None
    # The same argument list as the generated pack(): wire order, arrays element by element.
    args = []
    for name, length in zip(msgtype.ordered_fieldnames, msgtype.array_lengths):  # both in wire order
        args += [f"m.{name}"] if length == 0 else [f"m.{name}[{k}]" for k in range(length)]
    build = eval(f"lambda m, _pack=unpacker.pack: _pack({', '.join(args)})",  # noqa: S307
                 {"unpacker": msgtype.unpacker})
    plan = (build, msgtype.id, bytes([msgtype.crc_extra]))
    _pack_plans[msgtype] = plan
    return plan


def pack(msg: armlink.MAVLink_message, mav: armlink.MAVLink) -> bytes:
    """`msg.pack(mav)` for an unsigned MAVLink 2 frame, byte for byte, in a fraction of the time; the
    generated pack() when `mav` signs or the message type has char fields. Like pack(), it sets the
    message's header, buffer, payload and CRC, and does not advance `mav.seq`."""
    msgtype = type(msg)
    plan = _pack_plans.get(msgtype, _MISSING)
    if plan is _MISSING:
        plan = _pack_plan(msgtype)
    if plan is None or mav.signing.sign_outgoing or _crc is None:
        return msg.pack(mav)
    build, msg_id, crc_extra = plan
    payload = build(msg)
    # MAVLink 2 truncates trailing zero bytes, keeping at least one.
    body = payload.rstrip(b"\x00") or payload[:1]
    mlen = len(body)
    header = _V2_HEADER.pack(V2, mlen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                             msg_id & 0xFFFF, msg_id >> 16)
    frame = header + body
    crc = _crc(crc_extra, _crc(memoryview(frame)[1:], 0xFFFF))
    frame += crc.to_bytes(2, "little")
    msg._header = _header(msg_id, 0, mlen, mav.seq, mav.srcSystem, mav.srcComponent)
    msg._payload = body
    msg._crc = crc
    msg._msgbuf = bytearray(frame)
    return frame


class FastMAVLink(armlink.MAVLink):
    """The generated codec with fast framing and decoding, robust parsing and frame re-synchronisation.

    Bad input comes back from `parse_buffer` as MAVLink_bad_data items carrying `_kind` (one of the
    KIND_* names) instead of raising: one item per run of noise bytes, one per broken frame (whose start
    byte is then treated as noise and the bytes after it rescanned, so a stray start byte in line noise
    cannot swallow the valid frames after it).
    """

    def __init__(self, file=None, srcSystem: int = 0, srcComponent: int = 0) -> None:
        super().__init__(file, srcSystem, srcComponent)
        self.robust_parsing = True
        self._last_signature_failed = False

    # --- fast path ------------------------------------------------------------------------------------
    # pymavlink's generic framing and decode cost ~25 µs per frame in pure Python, which is most of a 1 kHz
    # loop's budget on a small CPU. parse_buffer below frames whole buffers with bytes.find/slicing, and
    # decode() takes a precomputed per-message plan for unsigned MAVLink 2 frames; everything else
    # (signed frames, signing on, MAVLink 1, unknown ids) goes through the generated decode unchanged.
    # tests/test_link_conformance.py checks both give identical messages for every dialect message.

    def parse_buffer(self, s):
        """Decode every complete frame in the buffered bytes + `s`; bad input comes back as tagged
        MAVLink_bad_data (see the class docstring). None when nothing completed."""
        buf = self.buf
        if self.buf_index:
            del buf[: self.buf_index]
            self.buf_index = 0
        buf.extend(s)
        self.total_bytes_received += len(s)
        fast = self._fast if self.signing.secret_key is None and _crc is not None else None
        out = []
        i, n = 0, len(buf)
        while i < n:
            b = buf[i]
            if b != V2 and b != V1:
                j2, j1 = buf.find(_V2_MARK, i), buf.find(_V1_MARK, i)
                j = n if j1 < 0 and j2 < 0 else (j2 if j1 < 0 else j1 if j2 < 0 else min(j1, j2))
                bad = armlink.MAVLink_bad_data(buf[i:j], "Bad prefix")
                bad._kind = KIND_NOISE
                out.append(bad)
                i = j
                continue
            h = parse_header(buf, i)
            if h is None:
                break  # a header still arriving
            flen = h.frame_len
            if n - i < flen:
                break
            mbuf = buf[i:i + flen]
            i += flen
            m = fast(mbuf, h) if fast is not None else None
            if m is None:
                m = self._decode_tagged(mbuf, h)
                kind = getattr(m, "_kind", None)
                if kind == KIND_FRAME or kind == KIND_UNKNOWN:
                    i -= flen - 1  # the start byte was noise: rescan from the byte after it
                    out.append(m)
                    continue
            self.total_packets_received += 1
            out.append(m)
        del buf[:i]
        self.expected_length = _EXPECT_ANY
        return out or None

    def _decode_tagged(self, mbuf: bytearray, h: FrameHeader):
        try:
            if h.incompat_flags & ~_SIGNED:
                raise armlink.MAVError(f"invalid incompat_flags 0x{h.incompat_flags:x}")
            m = self.decode(mbuf)
        except armlink.MAVError as err:
            bad = armlink.MAVLink_bad_data(mbuf, err.message)
            self.total_receive_errors += 1
            if err.message.startswith("Invalid signature"):
                bad._kind = KIND_SIGNATURE if h.signed else KIND_UNSIGNED
                self._last_signature_failed = False
            else:
                bad._kind = KIND_FRAME
            return bad
        except Exception as err:  # whatever the generated code trips over, bad input must not raise
            bad = armlink.MAVLink_bad_data(mbuf, f"undecodable frame: {err!r}")
            bad._kind = KIND_FRAME
            self.total_receive_errors += 1
            return bad
        if isinstance(m, armlink.MAVLink_unknown):
            bad = armlink.MAVLink_bad_data(mbuf, f"unknown message id {h.msgid}")
            bad._kind = KIND_UNKNOWN
            return bad
        return m

    def decode(self, msgbuf: bytearray):
        m = self._fast(msgbuf) if self.signing.secret_key is None and _crc is not None else None
        return m if m is not None else super().decode(msgbuf)

    @staticmethod
    def _fast(msgbuf: bytearray, h: FrameHeader | None = None):
        """An unsigned MAVLink 2 frame of a known type without char fields, decoded; None for anything
        else or anything wrong with it (the generated decoder then says what). `h`: its header, when the
        caller parsed it already."""
        if h is None:
            h = parse_header(msgbuf)
            if h is None:
                return None
        magic, mlen, incompat, compat, seq, sysid, compid, msg_id, _ = h
        if magic != V2 or incompat:
            return None
        plan = _plans.get(msg_id, _MISSING)
        if plan is _MISSING:
            plan = _plan(msg_id)
        if plan is None:
            return None
        msgtype, unpacker, size, fill, crc_extra, template = plan
        if template is None or mlen != len(msgbuf) - 12:
            return None
        mv = memoryview(msgbuf)
        crc = msgbuf[-2] | msgbuf[-1] << 8
        if _crc(crc_extra, _crc(mv[1:-2], 0xFFFF)) != crc:
            return None
        if mlen == size:
            t = unpacker.unpack_from(msgbuf, 10)
        else:
            payload = bytes(mv[10:-2])
            t = unpacker.unpack((payload + bytes(size - mlen)) if mlen < size else payload[:size])
        mv.release()
        d = template.copy()
        d.update(fill(t))
        d["_msgbuf"] = msgbuf
        d["_payload"] = msgbuf[6:-2]
        d["_crc"] = crc
        d["_header"] = _header(msg_id, compat, mlen, seq, sysid, compid)
        m = object.__new__(msgtype)
        m.__dict__ = d
        return m

    def parse_char(self, c):
        m = super().parse_char(c)
        if m is None:
            return None
        if isinstance(m, armlink.MAVLink_bad_data):
            reason = str(m.reason)
            if reason == "Bad prefix":
                m._kind = KIND_NOISE
                return m
            if reason.startswith("Invalid signature"):
                h = parse_header(m.data)
                m._kind = KIND_SIGNATURE if h is not None and h.signed else KIND_UNSIGNED
                self._last_signature_failed = False
                return m
            m._kind = KIND_FRAME
        elif isinstance(m, armlink.MAVLink_unknown):
            d = m.data
            h = parse_header(d)
            m = armlink.MAVLink_bad_data(d, f"unknown message id {h.msgid if h is not None else -1}")
            m._kind = KIND_UNKNOWN
        else:
            return m
        # Not a frame after all: the start byte was noise. Rescan from the byte after it, so a valid
        # frame that the bogus length swallowed is still found.
        self.buf = bytearray(m.data[1:]) + self.buf[self.buf_index:]
        self.buf_index = 0
        self.expected_length = _EXPECT_ANY
        return m

    def clear(self) -> int:
        """Drop the bytes buffered for a frame not yet complete (a partial frame from before a link
        dropped must not be glued to the bytes after it); returns how many were dropped."""
        dropped = self.buf_len()
        self.buf = bytearray()
        self.buf_index = 0
        self.expected_length = _EXPECT_ANY
        return dropped
