"""MAVLink 2 signing for armbridge links: the key file, the signing policy, and a verified codec.

A link signs every frame it sends and checks every frame it receives once it has a `SigningConfig`.
The secret key (32 bytes) lives in a file only its owner may read: `load_key()` refuses a file whose
mode grants group or others any access, naming the file and its mode. `armbridge keygen PATH` writes
a fresh random key with mode 0600.

Which message types may arrive unsigned is a set of names (`allow_unsigned`, default {"HEARTBEAT"});
ARM_SETPOINT is never accepted unsigned while signing is on, whatever that set says.

Why a subclass of the generated codec: pymavlink's `MAVLink.check_signature` records a stream's
timestamp *before* it verifies the signature, so one forged frame carrying a far-future timestamp and a
wrong signature makes every later genuine frame of that stream look like a replay (a lock-out attack).
`ArmlinkMAVLink.check_signature` verifies the signature first and only then advances the timestamp. It
also refuses a frame whose signature failed even when its type may arrive unsigned (pymavlink would fall
back to "allowed unsigned" and accept a forged HEARTBEAT), and it re-synchronises the parser after a bad
frame (see `parse_char`) so a stray start byte in line noise cannot swallow the valid frames after it.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import logging
import os
import stat
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from drivers import armlink

logger = logging.getLogger(__name__)

KEY_LEN = 32
#: MAVLink signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_S = 1420070400
DEFAULT_ALLOW_UNSIGNED = frozenset({"HEARTBEAT"})
#: Never accepted unsigned while signing is on: a forged set-point moves the arm.
NEVER_UNSIGNED = frozenset({"ARM_SETPOINT"})

# Kinds of rejected input, attached as `_kind` to the MAVLink_bad_data the codec returns.
KIND_NOISE = "noise"          # bytes before any start marker
KIND_FRAME = "frame"          # bad CRC, bad length, bad flags: not a frame after all
KIND_UNKNOWN = "unknown"      # a message id the dialect does not know (its CRC cannot be checked)
KIND_SIGNATURE = "signature"  # signed, but the signature is wrong or the timestamp is a replay
KIND_UNSIGNED = "unsigned"    # unsigned, and this message type must be signed


class SigningError(Exception):
    """A key file or signing setting is unusable (the link wraps it in LinkInitializationError)."""


def signing_timestamp_now() -> int:
    """The current time as a MAVLink signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return max(0, (time.time_ns() // 10_000) - _SIGNING_EPOCH_S * 100_000)


def load_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte secret key (raw, or 64 hex digits) from a file only its owner can read."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as err:
        raise SigningError(f"signing key file {p}: cannot stat: {err.strerror or err}") from err
    if not stat.S_ISREG(st.st_mode):
        raise SigningError(f"signing key file {p}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise SigningError(
            f"signing key file {p} has mode {mode:04o}: it must not be readable by group or others "
            f"(run: chmod 600 {p})")
    try:
        data = p.read_bytes()
    except OSError as err:
        raise SigningError(f"signing key file {p}: cannot read: {err.strerror or err}") from err
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningError(f"signing key file {p}: expected {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits, "
                       f"got {len(data)} bytes")


def write_key(path: str | os.PathLike, key: bytes | None = None, overwrite: bool = False) -> bytes:
    """Write a (fresh random) 32-byte key to `path` with mode 0600; never widens an existing file."""
    key = os.urandom(KEY_LEN) if key is None else key
    if len(key) != KEY_LEN:
        raise SigningError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)  # the umask or an existing file may have left wider bits
        os.write(fd, key)
    finally:
        os.close(fd)
    return key


def _message_id(name: str) -> int:
    try:
        return getattr(armlink, f"MAVLINK_MSG_ID_{name.upper()}")
    except AttributeError as err:
        raise SigningError(f"unknown message type {name!r} in allow_unsigned") from err


@dataclass(frozen=True)
class SigningConfig:
    """How a link signs and checks frames.

    key: the 32-byte secret. link_id: this link's signing stream id (0..255). allow_unsigned: message
    type names accepted without a signature (ARM_SETPOINT is refused regardless). sign_outgoing: sign what
    this link sends.
    """

    key: bytes
    link_id: int = 0
    allow_unsigned: frozenset[str] = field(default=DEFAULT_ALLOW_UNSIGNED)
    sign_outgoing: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.key, (bytes, bytearray)) or len(self.key) != KEY_LEN:
            raise SigningError(f"a signing key is {KEY_LEN} bytes")
        if not 0 <= int(self.link_id) <= 255:
            raise SigningError(f"link_id must be 0..255, got {self.link_id}")
        names = frozenset(n.upper() for n in self.allow_unsigned)
        forbidden = names & NEVER_UNSIGNED
        if forbidden:
            raise SigningError(f"{', '.join(sorted(forbidden))} may never arrive unsigned while signing is on")
        for n in names:
            _message_id(n)
        object.__setattr__(self, "allow_unsigned", names)

    @classmethod
    def from_key_file(cls, path: str | os.PathLike, **kwargs) -> "SigningConfig":
        return cls(key=load_key(path), **kwargs)

    @property
    def allow_unsigned_ids(self) -> frozenset[int]:
        return frozenset(_message_id(n) for n in self.allow_unsigned)


_crc = armlink.mcrf4xx  # fastcrc (a pymavlink dependency); None -> generated decode only
_V2_HEADER = struct.Struct("<xBxBBBBHB")
_plans: dict[int, tuple | None] = {}
_MISSING = object()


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
    fill = eval(f"lambda t: {{{', '.join(exprs)}}}")  # noqa: S307 - built from the dialect's own field table
    # Char fields get converted by the constructors (bytes -> str, with a raw copy): those types keep them.
    template = None if any(b < 0 for _, b in fields) else msgtype(*fill(zero).values()).__dict__
    plan = (msgtype, unpacker, unpacker.size, fill, bytes([msgtype.crc_extra]), template)
    _plans[msg_id] = plan
    return plan


class ArmlinkMAVLink(armlink.MAVLink):
    """The generated codec with signature-first verification and frame re-synchronisation.

    Always parses robustly: bad input comes back from `parse_buffer` as MAVLink_bad_data items carrying
    `_kind` (one of the KIND_* names) instead of raising.
    """

    def __init__(self, file=None, srcSystem: int = 0, srcComponent: int = 0) -> None:
        super().__init__(file, srcSystem, srcComponent)
        self.robust_parsing = True
        self._allowed_unsigned: frozenset[int] = frozenset()
        self._last_signature_failed = False

    def configure_signing(self, config: SigningConfig | None) -> None:
        s = self.signing
        if config is None:
            s.secret_key, s.sign_outgoing, s.allow_unsigned_callback = None, False, None
            return
        s.secret_key = bytes(config.key)
        s.link_id = int(config.link_id)
        s.sign_outgoing = config.sign_outgoing
        s.timestamp = signing_timestamp_now()
        s.stream_timestamps = {}
        self._allowed_unsigned = config.allow_unsigned_ids - {armlink.MAVLINK_MSG_ID_ARM_SETPOINT}
        s.allow_unsigned_callback = ArmlinkMAVLink._allow_unsigned

    @staticmethod
    def _allow_unsigned(mav: "ArmlinkMAVLink", msg_id: int) -> bool:
        # pymavlink also asks this after a *failed* signature; a frame that claims a signature and
        # fails it is a forgery whatever its type.
        failed, mav._last_signature_failed = mav._last_signature_failed, False
        return not failed and msg_id in mav._allowed_unsigned

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """Verify the signature, then the timestamp; only a verified frame advances the stream."""
        assert self.signing.secret_key is not None
        self._last_signature_failed = True
        expected = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        tlow, thigh = struct.unpack("<IH", msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream_key = (msgbuf[-13], srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream_key)
        if last is not None:
            if timestamp <= last:
                return False  # replay, or an old frame
        elif timestamp + 6000 * 1000 < self.signing.timestamp:
            return False  # a new stream more than a minute in the past
        self.signing.stream_timestamps[stream_key] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        self._last_signature_failed = False
        return True

    # --- fast path -----------------------------------------------------------------------------------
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
            if b != 0xFD and b != 0xFE:
                j2, j1 = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                j = n if j1 < 0 and j2 < 0 else (j2 if j1 < 0 else j1 if j2 < 0 else min(j1, j2))
                bad = armlink.MAVLink_bad_data(buf[i:j], "Bad prefix")
                bad._kind = KIND_NOISE
                out.append(bad)
                i = j
                continue
            if n - i < 3:
                break
            if b == 0xFD:
                flen = buf[i + 1] + 12 + (armlink.MAVLINK_SIGNATURE_BLOCK_LEN if buf[i + 2] & 1 else 0)
            else:
                flen = buf[i + 1] + 8
            if n - i < flen:
                break
            mbuf = buf[i:i + flen]
            i += flen
            m = fast(mbuf) if fast is not None else None
            if m is None:
                m = self._decode_tagged(mbuf)
                kind = getattr(m, "_kind", None)
                if kind == KIND_FRAME or kind == KIND_UNKNOWN:
                    i -= flen - 1  # the start byte was noise: rescan from the byte after it
                    out.append(m)
                    continue
            self.total_packets_received += 1
            out.append(m)
        del buf[:i]
        self.expected_length = armlink.HEADER_LEN_V1 + 2
        return out or None

    def _decode_tagged(self, mbuf: bytearray):
        try:
            if mbuf[0] == 0xFD and mbuf[2] & ~armlink.MAVLINK_IFLAG_SIGNED:
                raise armlink.MAVError(f"invalid incompat_flags 0x{mbuf[2]:x}")
            m = self.decode(mbuf)
        except armlink.MAVError as err:
            bad = armlink.MAVLink_bad_data(mbuf, err.message)
            self.total_receive_errors += 1
            if err.message.startswith("Invalid signature"):
                bad._kind = KIND_SIGNATURE if mbuf[0] == 0xFD and mbuf[2] & 1 else KIND_UNSIGNED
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
            msg_id = mbuf[7] | mbuf[8] << 8 | mbuf[9] << 16 if mbuf[0] == 0xFD else mbuf[5]
            bad = armlink.MAVLink_bad_data(mbuf, f"unknown message id {msg_id}")
            bad._kind = KIND_UNKNOWN
            return bad
        return m

    def decode(self, msgbuf: bytearray):
        m = self._fast(msgbuf) if self.signing.secret_key is None and _crc is not None else None
        return m if m is not None else super().decode(msgbuf)

    @staticmethod
    def _fast(msgbuf: bytearray):
        """An unsigned MAVLink 2 frame of a known type without char fields, decoded; None for anything
        else or anything wrong with it (the generated decoder then says what)."""
        if msgbuf[0] != 0xFD or msgbuf[2]:
            return None
        mlen, compat, seq, sysid, compid, lo, hi = _V2_HEADER.unpack_from(msgbuf)
        msg_id = lo | hi << 16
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
        d["_header"] = armlink.MAVLink_header(msg_id, 0, compat, mlen, seq, sysid, compid)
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
                signed = len(m.data) > 2 and bool(m.data[0] == armlink.PROTOCOL_MARKER_V2
                                                  and m.data[2] & armlink.MAVLINK_IFLAG_SIGNED)
                m._kind = KIND_SIGNATURE if signed else KIND_UNSIGNED
                self._last_signature_failed = False
                return m
            m._kind = KIND_FRAME
        elif isinstance(m, armlink.MAVLink_unknown):
            d = m.data
            msg_id = d[7] | d[8] << 8 | d[9] << 16 if len(d) >= 10 and d[0] == armlink.PROTOCOL_MARKER_V2 else -1
            m = armlink.MAVLink_bad_data(d, f"unknown message id {msg_id}")
            m._kind = KIND_UNKNOWN
        else:
            return m
        # Not a frame after all: the start byte was noise. Rescan from the byte after it, so a valid
        # frame that the bogus length swallowed is still found.
        self.buf = bytearray(m.data[1:]) + self.buf[self.buf_index:]
        self.buf_index = 0
        self.expected_length = armlink.HEADER_LEN_V1 + 2
        return m


def cli(argv: list[str], prog: str) -> int:
    """`armbridge keygen [PATH]`: write a random 32-byte signing key with mode 0600."""
    ap = argparse.ArgumentParser(prog=prog, description="Write a random 32-byte MAVLink 2 signing key "
                                 "(raw bytes, mode 0600). Give the same file to every component of the rig.")
    ap.add_argument("path", nargs="?", default="armbridge.key", help="key file to create (default: %(default)s)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing file")
    args = ap.parse_args(argv)
    try:
        write_key(args.path, overwrite=args.force)
    except FileExistsError:
        print(f"{prog}: {args.path} exists (use --force to overwrite)")
        return 1
    except (OSError, SigningError) as err:
        print(f"{prog}: cannot write {args.path}: {err}")
        return 1
    print(f"wrote a {KEY_LEN}-byte signing key to {args.path} (mode 0600)")
    return 0
