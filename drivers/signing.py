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
refuses a timestamp more than a minute ahead of this machine's clock (accepted, one frame from a clock
set an hour ahead would make every genuine new stream "a minute in the past": no operator disarm for an
hour) and, for a stream it has not heard yet, one signed more than 3 s before the link was opened (a frame
copied from an earlier session's recording, replayed to a restarted daemon whose replay memory starts
empty; the 3 s are for a device's frames that waited in the port's buffer while the daemon started). It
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
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from armbridge.drivers import armlink, codec

logger = logging.getLogger(__name__)

KEY_LEN = 32
#: MAVLink signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
_SIGNING_EPOCH_S = 1420070400
DEFAULT_ALLOW_UNSIGNED = frozenset({"HEARTBEAT"})
#: How far ahead of this machine's clock a signed frame's timestamp may be (10 µs units: 60 s).
FUTURE_LIMIT = 6000 * 1000
#: How long before the link opened a stream not heard yet may have been signed (10 µs units: 3 s): a
#: device that streamed before the daemon started has its last frames waiting in the port's buffer.
NOT_BEFORE_SLACK = 300 * 1000
#: Never accepted unsigned while signing is on: a forged set-point moves the arm.
NEVER_UNSIGNED = frozenset({"ARM_SETPOINT"})

# Kinds of rejected input (armbridge.drivers.codec tags each MAVLink_bad_data with one), re-exported here.
KIND_NOISE, KIND_FRAME, KIND_UNKNOWN = codec.KIND_NOISE, codec.KIND_FRAME, codec.KIND_UNKNOWN
KIND_SIGNATURE, KIND_UNSIGNED = codec.KIND_SIGNATURE, codec.KIND_UNSIGNED


class SigningError(Exception):
    """A key file or signing setting is unusable (the link wraps it in LinkInitializationError)."""


def signing_timestamp_now() -> int:
    """The current time as a MAVLink signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return max(0, (time.time_ns() // 10_000) - _SIGNING_EPOCH_S * 100_000)


def load_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte secret key (raw, or 64 hex digits) from a regular file only its owner can read.

    A symlink is followed: the checks apply to the file it points to, which the messages name. The file
    is checked before it is opened (a FIFO or a device is never opened) and again on the open descriptor
    (so a file swapped in between is refused), and at most a few hundred bytes are read."""
    p = Path(path)
    shown = str(p)
    if p.is_symlink():
        shown = f"{p} (a symlink to {os.path.realpath(p)})"
    try:
        st = p.stat()
    except OSError as err:
        raise SigningError(f"signing key file {shown}: cannot stat: {err.strerror or err}") from err
    _check_key_file(st, shown, p)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_CLOEXEC | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as err:
        raise SigningError(f"signing key file {shown}: cannot read: {err.strerror or err}") from err
    try:
        fst = os.fstat(fd)
        if (fst.st_dev, fst.st_ino) != (st.st_dev, st.st_ino):
            raise SigningError(f"signing key file {shown}: replaced while being read")
        _check_key_file(fst, shown, p)
        data = os.read(fd, _KEY_FILE_MAX + 1)
    except OSError as err:
        raise SigningError(f"signing key file {shown}: cannot read: {err.strerror or err}") from err
    finally:
        os.close(fd)
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningError(f"signing key file {shown}: expected {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits, "
                       f"got {len(data)} bytes")


#: A key file is 32 bytes or 64 hex digits (and a little whitespace): anything larger is not a key.
_KEY_FILE_MAX = 256


def _check_key_file(st: os.stat_result, shown: str, p: Path) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else \
            "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else \
            "a socket" if stat.S_ISSOCK(st.st_mode) else "not a file"
        raise SigningError(f"signing key file {shown}: not a regular file ({kind})")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise SigningError(
            f"signing key file {shown} has mode {mode:04o}: it must not be readable by group or others "
            f"(run: chmod 600 {p})")
    if st.st_size > _KEY_FILE_MAX:
        raise SigningError(f"signing key file {shown}: {st.st_size} bytes, too large for a key "
                           f"({KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits)")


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




class ArmlinkMAVLink(codec.FastMAVLink):
    """The fast codec (armbridge.drivers.codec: robust parsing, bad input tagged with `_kind`) with signature-first
    verification. With a key set, every frame goes through the generated decoder, which calls
    `check_signature` below."""

    def __init__(self, file=None, srcSystem: int = 0, srcComponent: int = 0) -> None:
        super().__init__(file, srcSystem, srcComponent)
        self._allowed_unsigned: frozenset[int] = frozenset()
        self._last_signature_failed = False
        self._not_before = 0   # signing timestamp: new streams signed earlier are refused (configure_signing)

    def configure_signing(self, config: SigningConfig | None) -> None:
        s = self.signing
        if config is None:
            s.secret_key, s.sign_outgoing, s.allow_unsigned_callback = None, False, None
            return
        s.secret_key = bytes(config.key)
        s.link_id = int(config.link_id)
        s.sign_outgoing = config.sign_outgoing
        s.timestamp = signing_timestamp_now()
        self._not_before = s.timestamp - NOT_BEFORE_SLACK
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
        sig = codec.parse_signature(msgbuf)
        if sig is None:
            return False
        # the MAC covers the whole frame up to the signature itself
        expected = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-len(sig.signature)])).digest()[:6]
        if not hmac.compare_digest(expected, sig.signature):
            return False
        timestamp = sig.timestamp
        if timestamp > signing_timestamp_now() + FUTURE_LIMIT:
            # from a clock set wrong (or a key holder's game): accepted, it would move the link's
            # reference past every genuine frame, and no operator tool could send a disarm for hours
            return False
        stream_key = (sig.link_id, srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream_key)
        if last is not None:
            if timestamp <= last:
                return False  # replay, or an old frame
        elif timestamp + 6000 * 1000 < self.signing.timestamp:
            return False  # a new stream more than a minute in the past
        elif timestamp < self._not_before:
            # signed (well) before this link was opened: a frame from an earlier session (a recording
            # holds them), which this process's empty replay memory cannot otherwise tell from a fresh one
            return False
        self.signing.stream_timestamps[stream_key] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        self._last_signature_failed = False
        return True



def cli(argv: list[str], prog: str) -> int:
    """`armbridge keygen [PATH]`: write a random 32-byte signing key with mode 0600."""
    ap = argparse.ArgumentParser(prog=prog, description="Write a random 32-byte MAVLink 2 signing key "
                                 "(raw bytes, mode 0600). Give the same file to every component of the rig. Exit 0 written, 2 the "
                                 "file exists (without --force) or cannot be written.")
    ap.add_argument("path", nargs="?", default="armbridge.key", help="key file to create (default: %(default)s)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing file")
    args = ap.parse_args(argv)
    try:
        write_key(args.path, overwrite=args.force)
    except FileExistsError:
        print(f"{prog}: {args.path} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    except (OSError, SigningError) as err:
        print(f"{prog}: cannot write {args.path}: {err}", file=sys.stderr)
        return 2
    print(f"wrote a {KEY_LEN}-byte signing key to {args.path} (mode 0600)")
    return 0
