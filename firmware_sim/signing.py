"""MAVLink 2 signing in the simulated firmware: the key file, the incoming check, the stream timestamps.

Written on the dialect alone (hashlib + `armbridge.drivers.armlink`), not on the host's `armbridge.drivers.signing`, so a
bug on one side cannot hide the same bug on the other.

The check runs on every decoded frame (the codec itself decodes without a key, so a signed frame's
signature is still there, unchecked, in `msg.get_msgbuf()`), in this order:

1. unsigned frame: accepted only if its type is in `allow_unsigned` (default {"HEARTBEAT"}); never for
   ARM_SETPOINT, COMMAND_LONG or PARAM_SET (they move the arm or change how it moves);
2. signed frame: the signature (SHA-256 of key + frame up to the timestamp, first 6 bytes) is verified
   FIRST, in constant time; a frame that fails is rejected whatever its type;
3. then the timestamp: it must be newer than the last accepted one of its stream (link_id, sysid,
   compid), or, for a new stream, no more than a minute behind our clock;
4. only then does the stream's timestamp advance.

pymavlink's generated `MAVLink.check_signature` stores the timestamp before it verifies the signature
(step 4 before step 2): one forged frame with a far-future timestamp and a wrong signature would make
every later genuine frame of that stream look like a replay, locking the real host out.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct
import time
from pathlib import Path

from armbridge.drivers import armlink as al

KEY_LEN = 32
#: MAVLink signing timestamps count 10 us units since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_S = 1420070400
#: A new stream may start at most this far behind our clock (10 us units: one minute, as pymavlink).
NEW_STREAM_MAX_AGE = 6000 * 1000
DEFAULT_ALLOW_UNSIGNED = frozenset({"HEARTBEAT"})
#: Never accepted unsigned while signing is on.
MUST_BE_SIGNED = frozenset({"ARM_SETPOINT", "COMMAND_LONG", "PARAM_SET"})

# Verdicts of SignatureVerifier.check; the rejections are counted as sim.stats["sig_rejects_<verdict>"].
ACCEPTED = "accepted"
UNSIGNED = "unsigned"            # unsigned, and its type must be signed
BAD_SIGNATURE = "bad_signature"  # signed, signature wrong (whatever the timestamp says)
REPLAYED = "replayed"            # signature right, timestamp not newer than the stream's last (or stale)
REJECTIONS = (UNSIGNED, BAD_SIGNATURE, REPLAYED)

_TIMESTAMP = struct.Struct("<IH")


class KeyFileError(ValueError):
    """The signing key file is missing, unreadable, too open or not a key."""


def timestamp_now() -> int:
    """Wall-clock time as a MAVLink signing timestamp (10 us units since 2015-01-01 UTC)."""
    return max(0, time.time_ns() // 10_000 - _SIGNING_EPOCH_S * 100_000)


def load_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte key (raw, or 64 hex digits) from a file no group or other may access."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as err:
        raise KeyFileError(f"signing key file {p}: cannot stat: {err.strerror or err}") from err
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"signing key file {p}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"signing key file {p} has mode {mode:04o}: it must not be readable by group "
                           f"or others (run: chmod 600 {p})")
    try:
        data = p.read_bytes()
    except OSError as err:
        raise KeyFileError(f"signing key file {p}: cannot read: {err.strerror or err}") from err
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise KeyFileError(f"signing key file {p}: expected {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits, "
                       f"got {len(data)} bytes")


def check_allow_unsigned(names) -> frozenset[str]:
    """Upper-cased message names; ValueError for an unknown name or one that must be signed."""
    out = frozenset(str(n).strip().upper() for n in names)
    forbidden = out & MUST_BE_SIGNED
    if forbidden:
        raise ValueError(f"{', '.join(sorted(forbidden))} may never arrive unsigned while signing is on")
    for n in out:
        if not hasattr(al, f"MAVLINK_MSG_ID_{n}"):
            raise ValueError(f"unknown message type {n!r} in allow_unsigned")
    return out


def configure_outgoing(mav: al.MAVLink, key: bytes, link_id: int = 0) -> None:
    """Make a codec instance sign what it packs (its timestamp starts at the wall clock)."""
    mav.signing.secret_key = bytes(key)
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = timestamp_now()


class SignatureVerifier:
    """Checks incoming frames against one key; keeps the last accepted timestamp per stream."""

    def __init__(self, key: bytes, allow_unsigned=DEFAULT_ALLOW_UNSIGNED, clock=timestamp_now):
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes")
        self._key = bytes(key)
        names = check_allow_unsigned(allow_unsigned)
        self.allow_unsigned = names
        self._allowed_ids = frozenset(getattr(al, f"MAVLINK_MSG_ID_{n}") for n in names)
        self._clock = clock
        self._latest = 0  # the newest timestamp accepted from anyone
        #: (link_id, sysid, compid) -> last accepted timestamp (10 us units)
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}

    def check(self, frame: bytes | bytearray) -> str:
        """Verdict for one whole frame that already passed its CRC (ACCEPTED or one of REJECTIONS)."""
        signed = frame[0] == al.PROTOCOL_MARKER_V2 and bool(frame[2] & al.MAVLINK_IFLAG_SIGNED)
        if not signed:
            if frame[0] == al.PROTOCOL_MARKER_V2:
                msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
            else:
                msg_id = frame[5]
            return ACCEPTED if msg_id in self._allowed_ids else UNSIGNED
        # 1. the signature, before anything the frame claims is believed
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return BAD_SIGNATURE
        # 2. the timestamp of a frame we now know the key holder made
        tlow, thigh = _TIMESTAMP.unpack_from(frame, len(frame) - 12)
        ts = tlow | thigh << 32
        stream = (frame[-13], frame[5], frame[6])
        last = self.stream_timestamps.get(stream)
        if last is not None:
            if ts <= last:
                return REPLAYED
        elif ts + NEW_STREAM_MAX_AGE < max(self._clock(), self._latest):
            return REPLAYED  # a "new" stream more than a minute old: a recording played back
        # 3. only a verified, fresh frame advances its stream
        self.stream_timestamps[stream] = ts
        self._latest = max(self._latest, ts)
        return ACCEPTED
