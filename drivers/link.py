"""The link layer: one MAVLink 2 stream over serial, UDP, TCP or an in-process pair, chosen by URL.

    from armbridge.drivers.link import open_link
    with open_link("serial:///dev/ttyUSB0?baud=921600") as link:   # as armbridge.drivers.names.HOST
        link.send(msg)                    # -> Sent(raw, t_ns, written)
        rx = link.recv(timeout=0.01)      # -> Received(msg, raw, t_ns, signed) or None
        link.stats, link.is_up(), link.peers
        link.add_tap(fn)                  # fn(direction, raw, t_ns, read_id) for every frame in and out

Design (python-can style): `Link` is a small abstract class; each URL scheme has one handler module in
`drivers/transports/` implementing a handful of private hooks (`_open_transport`, `_close_transport`,
`_fileno`, `_read`, `_write`). There is no background thread: `recv()` waits on the file descriptor
with select(), reads what is there with os.read / sock.recv, and decodes it with the dialect's
`parse_buffer` (through `armbridge.drivers.signing.ArmlinkMAVLink`, which verifies signatures properly and
re-synchronises after bad frames). Heartbeats go out from within `send()` / `recv()` when due.

After `open()` nothing raises into the caller's loop: a vanished device or a dropped connection is a
link-down event and a counter; `recv()` keeps returning None while reopen attempts are made inside it
with exponential backoff (50 ms doubling to 2 s), and `send()` returns a `Sent` with written=False.
Bad bytes never raise either: they are counted in `stats` and logged at a limited rate.

Taps (python-can's Listener idea): `add_tap(fn)` registers a callable that sees every frame that
crossed the wire, from the one place that knows it: each accepted frame ("rx", when its read is decoded)
and each written frame ("tx": the caller's and the link's own HEARTBEATs). So a recorder registered once
per link misses nothing that `stats.frames_in` / `frames_out` count, and records nothing they do not:
rejected frames (bad CRC, unknown, bad signature, unsigned where signing is required) and frames not
written (`tx_dropped`) stay counters, and `send_raw()` bytes (tests, fault injection) are not frames.

One reader at a time: call `recv()` from one thread. `send()` may be called from another thread.
"""

from __future__ import annotations

import abc
import collections
import errno
import importlib
import logging
import math
import os
import select
import struct
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from typing import Callable, Iterator

from armbridge.drivers import armlink, codec
from armbridge.drivers.names import HOST
from armbridge.drivers.arrival import ArrivalMonitor
from armbridge.drivers.signing import (KIND_FRAME, KIND_NOISE, KIND_SIGNATURE, KIND_UNKNOWN, KIND_UNSIGNED,
                             ArmlinkMAVLink, SigningConfig, SigningError, signing_timestamp_now)

logger = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
DEFAULT_MAX_AGE_S = 3.0
RECONNECT_MIN_S = 0.05
RECONNECT_MAX_S = 2.0
HEALTH_PERIOD_S = 0.5
READ_CHUNK = 4096
# A poll (recv(timeout=0) or a deadline reached) that read input without a frame in it reads on, up to
# this many reads or this long: one datagram of junk must not end the turn's reading, or a modest flood
# (1000 junk datagrams/s) fills the OS buffer and the operator's disarm is dropped there unread.
POLL_MAX_READS = 64
POLL_BUDGET_S = 0.0003
#: reads a due arrival summary may wait for an idle recv() before it is recomputed on the read path
ARRIVAL_MAX_DEFER_READS = 1024


# --- exceptions -------------------------------------------------------------------------------------

class LinkError(Exception):
    """Base of everything the link layer raises."""


class LinkInitializationError(LinkError):
    """The link cannot be set up: bad URL, device missing, key file unusable, address in use."""


class LinkOperationError(LinkError):
    """An operation is not possible in the link's current state (e.g. send on a closed link)."""


class LinkTimeoutError(LinkError):
    """A wait with a deadline ran out (e.g. no COMMAND_ACK in time)."""


# --- records ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Received:
    """One decoded frame. raw: exactly the frame's bytes on the wire; t_ns: host time (the link's clock,
    time.time_ns() unless the owner gave one) of the read that completed it."""

    msg: armlink.MAVLink_message
    raw: bytes
    t_ns: int
    # the link's read counter (`Link.read_id`) of the read that completed it: frames of one read share it
    read_id: int = 0
    # True only when the link has a key and this frame's signature (and timestamp) verified against it;
    # an unsigned frame the policy let through (allow_unsigned) is False, and so is every frame of a link
    # without signing. Whoever acts on a frame decides what an unverified one may do (the daemon: liveness).
    signed: bool = False


@dataclass(frozen=True)
class Sent:
    """One packed frame. raw: the bytes as sent; t_ns: host time (the link's clock) just before the write;
    written: False when the link was down (or had no peer yet) and the frame was dropped."""

    raw: bytes
    t_ns: int
    written: bool = True


@dataclass(frozen=True)
class PeerInfo:
    """What the link knows about one (sysid, compid) it has heard from. Times are the link's clock (time.time_ns() by default)."""

    sysid: int
    compid: int
    frames: int
    seq_gaps: int                    # missing sequence numbers (modulo 256) between accepted frames
    last_seq: int
    last_heard_ns: int
    last_heartbeat_ns: int | None
    heartbeat: armlink.MAVLink_heartbeat_message | None


@dataclass(frozen=True)
class LinkStats:
    """Counter snapshot of one link.

    bytes_in = bytes of accepted frames + bytes of well-formed but rejected frames (signature_rejects,
    unsigned_rejected) + bytes_discarded + bytes still buffered in the parser.
    """

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0               # accepted (decoded, signature policy passed)
    frames_out: int = 0              # written
    crc_errors: int = 0              # bad frames: CRC, length or flag errors (a start byte that lied)
    unknown_frames: int = 0          # frames with a message id the dialect does not know
    bytes_discarded: int = 0         # noise bytes and the start bytes of bad/unknown frames
    seq_gaps: int = 0                # sum over peers of missing sequence numbers
    signature_rejects: int = 0       # signed frames with a wrong signature or a replayed timestamp
    unsigned_rejected: int = 0       # unsigned frames of a type that must be signed
    tx_dropped: int = 0              # frames not written (link down, no peer yet, write failed)
    link_down_events: int = 0
    reconnects: int = 0
    tap_errors: int = 0              # calls of a tap (add_tap) that raised; the frame itself went through
    # inter-arrival statistics of the last reads and the bursty-delivery verdict (armbridge.drivers.arrival)
    arrival: dict = field(default_factory=dict)
    seq_gaps_by_component: dict = field(default_factory=dict)   # (sysid, compid) -> gaps
    last_heard_ns: dict = field(default_factory=dict)           # (sysid, compid) -> the link's clock, ns
    connected: bool = False          # the transport is open (not the same as is_up())


# --- URL --------------------------------------------------------------------------------------------

#: scheme -> (module, class). A bare path (no scheme) is the serial handler.
SCHEMES = {
    "serial": ("armbridge.drivers.transports.serial", "SerialLink"),
    "udp": ("armbridge.drivers.transports.udp", "UdpLink"),
    "tcp": ("armbridge.drivers.transports.tcp", "TcpLink"),
    "loop": ("armbridge.drivers.transports.loop", "LoopLink"),
    "fd": ("armbridge.drivers.transports.fd", "FdLink"),
}


@dataclass(frozen=True)
class ParsedUrl:
    scheme: str
    netloc: str
    path: str
    query: dict

    def flag(self, name: str, default: bool = False) -> bool:
        v = self.query.get(name)
        if v is None:
            return default
        if v.lower() in ("1", "true", "yes", "on"):
            return True
        if v.lower() in ("0", "false", "no", "off"):
            return False
        raise LinkInitializationError(f"URL option {name}={v!r}: expected 1/0, true/false")

    def integer(self, name: str, default: int) -> int:
        v = self.query.get(name)
        if v is None:
            return default
        try:
            return int(v)
        except ValueError as err:
            raise LinkInitializationError(f"URL option {name}={v!r}: expected an integer") from err


def parse_url(url: str, known_options: set[str] | None = None) -> ParsedUrl:
    """Split a link URL; a bare path (`/dev/pts/5`) is `serial` with that path."""
    if not isinstance(url, str) or not url:
        raise LinkInitializationError(f"link URL must be a non-empty string, got {url!r}")
    if "://" not in url:
        path, _, q = url.partition("?")
        return ParsedUrl("serial", "", path, _query(url, q, known_options))
    u = urllib.parse.urlsplit(url)
    return ParsedUrl(u.scheme.lower(), u.netloc, u.path, _query(url, u.query, known_options))


def _query(url: str, q: str, known: set[str] | None) -> dict:
    try:
        pairs = urllib.parse.parse_qsl(q, keep_blank_values=True, strict_parsing=bool(q))
    except ValueError as err:
        raise LinkInitializationError(f"link URL {url!r}: malformed query {q!r}") from err
    out = dict(pairs)
    if known is not None:
        unknown = set(out) - known
        if unknown:
            raise LinkInitializationError(
                f"link URL {url!r}: unknown option(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(known))})")
    return out


def host_port(url: str, netloc: str) -> tuple[str, int]:
    host, sep, port = netloc.rpartition(":")
    if not sep or not port:
        raise LinkInitializationError(f"link URL {url!r}: expected HOST:PORT")
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError as err:
        raise LinkInitializationError(f"link URL {url!r}: port {port!r} is not a number") from err
    if not 0 <= p <= 65535:
        raise LinkInitializationError(f"link URL {url!r}: port {p} out of range")
    return host, p


def open_link(url: str, **kwargs) -> "Link":
    """Create (not yet open) the link a URL names; see `Link.__init__` for the keyword arguments."""
    parsed = parse_url(url)
    try:
        module_name, class_name = SCHEMES[parsed.scheme]
    except KeyError as err:
        raise LinkInitializationError(
            f"link URL {url!r}: unknown scheme {parsed.scheme!r} (known: {', '.join(sorted(SCHEMES))})") from err
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(url, **kwargs)


def check_url(url: str) -> None:
    """Raise LinkInitializationError where `open_link(url)` would: the scheme, and the handler's own parsing
    of the URL and its declared options (the very constructor the link is made with). Opens nothing."""
    open_link(url, heartbeat=False)


# --- rate-limited logging ---------------------------------------------------------------------------

class _RateLimitedLog:
    """Log at most `burst` lines per key every `period_s`, saying how many were suppressed in between."""

    def __init__(self, log: logging.Logger, period_s: float = 5.0, burst: int = 1) -> None:
        self._log, self._period, self._burst = log, period_s, burst
        self._next: dict[str, float] = {}
        self._in_window: dict[str, int] = {}
        self._suppressed: dict[str, int] = collections.Counter()

    def admit(self, key, now: float | None = None) -> int | None:
        """None: hold this line back (counted); else how many were held back since the last one let
        through. `now` on any clock the caller keeps to (default: the monotonic clock)."""
        now = time.monotonic() if now is None else now
        if now < self._next.get(key, 0.0):
            n = self._in_window.get(key, 0)   # .get: another thread may be opening this window
            if n < self._burst:
                self._in_window[key] = n + 1
                return 0
            self._suppressed[key] += 1
            return None
        self._next[key] = now + self._period
        self._in_window[key] = 1
        return self._suppressed.pop(key, 0)

    def __call__(self, level: int, key: str, fmt: str, *args) -> None:
        n = self.admit(key)
        if n is None:
            return
        if n:
            fmt += " (%d similar suppressed)"
            args = (*args, n)
        self._log.log(level, fmt, *args)


RateLimitedLog = _RateLimitedLog  # for other parts that log per bad input (the daemon's refused commands)


_SCHEDSTAT = "/proc/thread-self/schedstat"


def _thread_run_wait_ns() -> int | None:
    """The calling thread's cumulative time waiting for a CPU (Linux schedstat), ns; None where absent.
    Read about once a second by the arrival monitor, to tell a late host from a bursty adapter."""
    try:
        with open(_SCHEDSTAT) as fh:
            return int(fh.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None


class _TransportLost(Exception):
    """Raised by a transport hook when the device or connection is gone."""


def default_heartbeat() -> armlink.MAVLink_heartbeat_message:
    """The host component's HEARTBEAT (onboard controller, no autopilot, active)."""
    return armlink.MAVLink_heartbeat_message(
        type=armlink.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=armlink.MAV_AUTOPILOT_INVALID, base_mode=0,
        custom_mode=0, system_status=armlink.MAV_STATE_ACTIVE, mavlink_version=3)


class _Peer:
    __slots__ = ("frames", "seq_gaps", "last_seq", "last_heard_ns", "last_heard_mono",
                 "last_heartbeat_ns", "last_heartbeat_mono", "heartbeat")

    def __init__(self) -> None:
        self.frames = self.seq_gaps = 0
        self.last_seq = -1
        self.last_heard_ns = 0
        self.last_heard_mono = 0.0
        self.last_heartbeat_ns: int | None = None
        self.last_heartbeat_mono: float | None = None
        self.heartbeat = None


# --- the abstract link ------------------------------------------------------------------------------

class Link(abc.ABC):
    """One MAVLink 2 stream. Subclasses implement the private transport hooks only."""

    #: URL options this handler accepts (checked when the URL is parsed).
    url_options: set[str] = set()
    #: Whether reopen attempts make sense after the transport is lost.
    reconnectable = True

    def __init__(self, url: str, *, source_system: int = HOST.sysid, source_component: int = HOST.compid,
                 signing: SigningConfig | str | os.PathLike | None = None,
                 heartbeat: bool | Callable[[], armlink.MAVLink_message] = True,
                 name: str | None = None, reconnect_min_s: float = RECONNECT_MIN_S,
                 reconnect_max_s: float = RECONNECT_MAX_S,
                 clock_ns: Callable[[], int] | None = None) -> None:
        self.url = url
        # host time stamped on frames in and out (Received.t_ns, Sent.t_ns); the daemon passes its
        # monotonic armbridge.daemon.clock.Clock.host_ns so a wall-clock step cannot age or freshen a frame
        self._clock_ns: Callable[[], int] = clock_ns or time.time_ns
        self.name = name or url
        self._parsed = parse_url(url, self.url_options)
        if not (0 <= source_system <= 255 and 0 <= source_component <= 255):
            raise LinkInitializationError(f"source ids must be 0..255, got {source_system}, {source_component}")
        if signing is not None and not isinstance(signing, SigningConfig):
            try:
                signing = SigningConfig.from_key_file(signing)
            except SigningError as err:
                raise LinkInitializationError(str(err)) from err
        self.signing: SigningConfig | None = signing
        self._mav = ArmlinkMAVLink(None, source_system, source_component)
        self._mav.configure_signing(signing)
        if heartbeat is True:
            self._heartbeat_factory: Callable[[], armlink.MAVLink_message] | None = default_heartbeat
        elif heartbeat is False or heartbeat is None:
            self._heartbeat_factory = None
        elif callable(heartbeat):
            self._heartbeat_factory = heartbeat
        else:
            raise LinkInitializationError(f"heartbeat must be True, False or a callable, got {heartbeat!r}")
        self._reconnect_min_s = reconnect_min_s
        self._reconnect_max_s = reconnect_max_s
        self.low_latency: bool | None = None        # serial only: set when low-latency mode is on
        self.low_latency_reason = "not a serial device"
        self._lock = threading.RLock()              # transport state and writes
        self._rx: collections.deque[Received] = collections.deque()
        self._peers: dict[tuple[int, int], _Peer] = {}
        self._c = collections.Counter()
        self._is_open = False
        self._connected = False
        self._in_recv = False
        self._recv_thread = 0
        self._down_pending: str | None = None
        self._next_reopen = 0.0
        self._backoff = reconnect_min_s
        self._next_heartbeat = 0.0
        self._has_health = type(self)._health is not Link._health
        self._next_health = 0.0
        self._recv_thread = 0
        self._ratelog = _RateLimitedLog(logger)
        self._taps: tuple[Callable[[str, bytes, int, int], object], ...] = ()
        self._read_id = 0  # completed reads with data, counted from open; frames of one read share it
        # bursty delivery (USB-serial adapters); the device path is known only once opened
        self._arrival = ArrivalMonitor(lambda: getattr(self, "device_path", None), _thread_run_wait_ns)
        self._arrival_due = 0  # reads since its summary fell due (recomputed in recv() when idle)

    # --- transport hooks (one set per back-end) ---

    @abc.abstractmethod
    def _open_transport(self) -> None:
        """Acquire the OS resources. Raise OSError or LinkInitializationError when it cannot."""

    @abc.abstractmethod
    def _close_transport(self) -> None:
        """Release every OS resource; idempotent, never raises."""

    @abc.abstractmethod
    def _fileno(self) -> int | None:
        """The descriptor recv() waits on, or None."""

    @abc.abstractmethod
    def _read(self) -> bytes:
        """Read what is available (after select said readable). b'' means nothing usable this time.
        Raise _TransportLost / OSError when the device or connection is gone."""

    @abc.abstractmethod
    def _write(self, data: bytes) -> bool:
        """Write one whole frame. Return False if there is nowhere to send (no peer yet).
        Raise _TransportLost / OSError when the device or connection is gone."""

    def _health(self) -> str | None:
        """Optional: a reason the transport is gone even though reads do not fail (e.g. the device path
        vanished), or None. Called from recv() about twice a second."""
        return None

    # --- lifecycle ---

    def open(self) -> "Link":
        """Open the transport; raises LinkInitializationError if it cannot. Idempotent."""
        with self._lock:
            if self._is_open:
                return self
            try:
                self._open_transport()
            except LinkInitializationError:
                self._close_transport()
                raise
            except OSError as err:
                self._close_transport()
                raise LinkInitializationError(f"{self.name}: cannot open: {err.strerror or err}") from err
            self._is_open = True
            self._connected = True
            self._next_heartbeat = 0.0
            logger.info("%s: open", self.name)
        return self

    def close(self) -> None:
        """Close the transport and release everything; idempotent."""
        with self._lock:
            if not self._is_open:
                return
            self._is_open = False
            self._connected = False
            self._close_transport()
            self._rx.clear()
            logger.info("%s: closed", self.name)

    def __enter__(self) -> "Link":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            if getattr(self, "_is_open", False):
                self.close()
        except Exception:
            pass

    def fileno(self) -> int | None:
        """The descriptor recv() would wait on right now (None while down), for callers that select()
        over several links; frames already decoded but not yet returned are counted by `pending`."""
        return self._fileno() if self._connected else None

    @property
    def pending(self) -> int:
        """Frames decoded and queued, returned by the next recv() calls without waiting."""
        return len(self._rx)

    def queued(self) -> tuple[Received, ...]:
        """The frames `pending` counts, oldest first (a snapshot; recv() still returns them). They all came
        in one read, so they carry the same receive time."""
        return tuple(self._rx)

    # --- taps ---

    def add_tap(self, tap: Callable[[str, bytes, int, int], object]) -> None:
        """Call `tap(direction, raw, t_ns, read_id)` for every frame in ("rx": accepted, in the read that
        decoded it, before recv() returns it) and out ("tx": written, HEARTBEATs included), on the thread
        that read or sent it. raw: the frame's exact bytes; t_ns: its Received/Sent time; read_id: for rx
        the read that completed it, for tx the last completed read. A tap runs on the caller's hot path:
        it must be quick and never block (the recorder only appends to a buffer). A tap that raises is
        counted (`stats.tap_errors`) and logged, never passed on into the caller's loop."""
        if not callable(tap):
            raise TypeError(f"a tap must be callable, got {tap!r}")
        with self._lock:
            self._taps = (*self._taps, tap)

    def remove_tap(self, tap: Callable[[str, bytes, int, int], object]) -> None:
        with self._lock:
            self._taps = tuple(t for t in self._taps if t is not tap)

    def _tap(self, direction: str, raw: bytes, t_ns: int) -> None:
        for tap in self._taps:
            try:
                tap(direction, raw, t_ns, self._read_id)
            except Exception as err:  # a listener's bug must not stop the control loop
                self._c["tap_errors"] += 1
                self._ratelog(logging.ERROR, "tap", "%s: tap %r failed: %s", self.name, tap, err)

    @property
    def read_id(self) -> int:
        """Reads that delivered bytes since the link was created (the id the last completed read gave its
        frames)."""
        return self._read_id

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def connected(self) -> bool:
        """The transport is open right now (a device fd or a socket), which says nothing about a peer."""
        return self._connected

    # --- sending ---

    def send(self, msg: armlink.MAVLink_message) -> Sent:
        """Pack `msg` with this link's sysid/compid/seq (and signature) and write it."""
        if not self._is_open:
            raise LinkOperationError(f"{self.name}: send on a closed link")
        self._maybe_heartbeat()
        return self._send_msg(msg)

    def send_raw(self, data: bytes) -> Sent:
        """Write bytes as they are (tests, fault injection). Counts bytes, not frames."""
        if not self._is_open:
            raise LinkOperationError(f"{self.name}: send on a closed link")
        with self._lock:
            t_ns = self._clock_ns()
            ok = self._write_guarded(bytes(data))
            if ok:
                self._c["bytes_out"] += len(data)
        return Sent(bytes(data), t_ns, ok)

    def _send_msg(self, msg: armlink.MAVLink_message) -> Sent:
        with self._lock:
            mav = self._mav
            if mav.signing.sign_outgoing:
                # Keep the signing clock near real time (pymavlink only adds 1 per frame), so a restarted
                # sender is never "a minute in the past" for its peers.
                mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now())
            try:
                raw = codec.pack(msg, mav)  # == msg.pack(mav), faster
            except (struct.error, TypeError, AttributeError) as err:
                # A caller's bug (a field out of its type's range, a missing field), not a link fault.
                raise ValueError(f"{self.name}: cannot pack {msg.get_type()}: {err}") from err
            mav.seq = (mav.seq + 1) % 256
            t_ns = self._clock_ns()
            ok = self._write_guarded(raw)
            if ok:
                self._c["bytes_out"] += len(raw)
                self._c["frames_out"] += 1
                if self._taps:  # under the lock: taps see frames in wire order, whatever thread sent them
                    self._tap("tx", raw, t_ns)
            else:
                self._c["tx_dropped"] += 1
        return Sent(raw, t_ns, ok)

    def _write_guarded(self, data: bytes) -> bool:
        if not self._connected:
            return False
        try:
            return bool(self._write(data))
        except (OSError, _TransportLost) as err:
            reason = f"write failed: {_describe(err)}"
            if self._in_recv and threading.get_ident() != self._recv_thread:
                # The reader may be in select() on this fd: let it close the transport.
                self._down_pending = reason
            else:
                self._lost(reason)
            return False

    def _maybe_heartbeat(self) -> None:
        if self._heartbeat_factory is None:
            return
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        # Keep the 1 Hz grid when calls come a little late, but never send a burst to catch up.
        self._next_heartbeat += HEARTBEAT_PERIOD_S
        if self._next_heartbeat <= now:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
        try:
            self._send_msg(self._heartbeat_factory())
        except Exception as err:  # a user-supplied factory must not break the caller's loop
            self._ratelog(logging.ERROR, "heartbeat", "%s: heartbeat factory failed: %s", self.name, err)

    # --- receiving ---

    def recv(self, timeout: float | None = None) -> Received | None:
        """The next frame, waiting at most `timeout` seconds (None: forever, 0: poll). None on timeout."""
        if not self._is_open:
            raise LinkOperationError(f"{self.name}: recv on a closed link")
        if self._rx:
            self._maybe_heartbeat()
            return self._rx.popleft()
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        extra_reads = 0
        self._in_recv = True
        self._recv_thread = threading.get_ident()
        try:
            while self._is_open:
                self._maybe_heartbeat()
                if self._down_pending is not None:
                    reason, self._down_pending = self._down_pending, None
                    self._lost(reason)
                now = time.monotonic()
                if not self._connected:
                    if self.reconnectable and now >= self._next_reopen:
                        self._try_reopen()
                        continue
                    wake = self._next_reopen if self.reconnectable else math.inf
                    fd = None
                else:
                    wake = math.inf
                    if self._has_health:
                        if now >= self._next_health:
                            self._next_health = now + HEALTH_PERIOD_S
                            reason = self._health()
                            if reason:
                                self._lost(reason)
                                continue
                        wake = self._next_health
                    fd = self._fileno()
                if self._heartbeat_factory is not None:
                    wake = min(wake, self._next_heartbeat)
                if deadline is not None:
                    wake = min(wake, deadline)
                wait = None if wake == math.inf else max(0.0, wake - now)
                if fd is None:
                    if wait is None:
                        wait = 0.1  # nothing to wait on and no deadline: poll the state slowly
                    time.sleep(wait)
                else:
                    try:
                        if self._arrival_due and not select.select([fd], [], [], 0)[0]:
                            # nothing to read: the reader is idle, so the arrival summary is recomputed
                            # now (0.1-1 ms), never between a read and the frames it delivered
                            self._update_arrival()
                            continue
                        readable, _, _ = select.select([fd], [], [], wait)
                    except (OSError, ValueError) as err:
                        self._lost(f"select failed: {_describe(err)}")
                        continue
                    if readable:
                        got = self._read_once()
                        if self._rx:
                            return self._rx.popleft()
                        if got and deadline is not None and time.monotonic() >= deadline:
                            # input but no frame (junk, a fragment): read on within the poll's budget
                            if extra_reads < POLL_MAX_READS and time.monotonic() - deadline < POLL_BUDGET_S:
                                extra_reads += 1
                                continue
                            self._ratelog(logging.WARNING, "flood", "%s: more input without frames than a poll "
                                          "reads (%d reads in %.1f ms): a flood? frames behind it wait in the OS "
                                          "buffer and may be dropped there", self.name, extra_reads + 1,
                                          (time.monotonic() - deadline) * 1e3)
                if deadline is not None and time.monotonic() >= deadline:
                    return None
            return None
        finally:
            self._in_recv = False

    def __iter__(self) -> Iterator[Received]:
        """Yield frames until the link is closed."""
        while self._is_open:
            rx = self.recv(timeout=0.2)
            if rx is not None:
                yield rx

    def _read_once(self) -> int:
        """Read once and decode what came; the number of bytes read."""
        try:
            data = self._read()
        except (OSError, _TransportLost) as err:
            self._lost(f"read failed: {_describe(err)}")
            return 0
        if data:
            self._feed(data, self._clock_ns())
        return len(data)

    def _feed(self, data: bytes, t_ns: int) -> None:
        """Decode bytes; accepted frames go to the receive queue, everything else to the counters."""
        c = self._c
        c["bytes_in"] += len(data)
        self._read_id += 1
        msgs = self._mav.parse_buffer(data)
        accepted = 0
        if msgs:
            mono = time.monotonic()
            for m in msgs:
                kind = getattr(m, "_kind", None)
                if kind is None:
                    self._accept(m, t_ns, mono)
                    accepted += 1
                else:
                    self._reject(m, kind)
        if self._arrival.record(t_ns, len(data), accepted):
            self._arrival_due += 1
            if self._arrival_due > ARRIVAL_MAX_DEFER_READS:  # a reader that is never idle: here, then
                self._update_arrival()

    def _update_arrival(self) -> None:
        self._arrival_due = 0
        burst = self._arrival.update()
        if burst is not None:  # logged once per link
            logger.warning("%s: %s", self.name, burst.message)

    def _accept(self, m: armlink.MAVLink_message, t_ns: int, mono: float) -> None:
        c = self._c
        c["frames_in"] += 1
        h = m.get_header()
        key = (h.srcSystem, h.srcComponent)
        peer = self._peers.get(key)
        if peer is None:
            peer = self._peers[key] = _Peer()
            logger.info("%s: new peer sysid=%d compid=%d", self.name, *key)
        elif peer.last_seq >= 0:
            gap = (h.seq - peer.last_seq - 1) % 256
            if gap:
                peer.seq_gaps += gap
                c["seq_gaps"] += gap
        peer.last_seq = h.seq
        peer.frames += 1
        peer.last_heard_ns = t_ns
        peer.last_heard_mono = mono
        if m.get_msgId() == armlink.MAVLINK_MSG_ID_HEARTBEAT:
            peer.last_heartbeat_ns = t_ns
            peer.last_heartbeat_mono = peer.last_heard_mono
            peer.heartbeat = m
        # _signed: set by the generated decoder when check_signature passed (never without a key)
        rx = Received(m, bytes(m.get_msgbuf()), t_ns, self._read_id, bool(getattr(m, "_signed", False)))
        self._rx.append(rx)
        self._heard_from(mono)
        if self._taps:
            self._tap("rx", rx.raw, t_ns)

    def _heard_from(self, mono: float) -> None:
        """A frame was accepted from the transport's current sender (a hook: UDP learns where to answer)."""

    def _reject(self, m: armlink.MAVLink_bad_data, kind: str) -> None:
        c = self._c
        n = len(m.data)
        if kind == KIND_NOISE:
            c["bytes_discarded"] += n
            self._ratelog(logging.WARNING, kind, "%s: discarded %d noise byte(s)", self.name, n)
        elif kind in (KIND_FRAME, KIND_UNKNOWN):
            c["crc_errors" if kind == KIND_FRAME else "unknown_frames"] += 1
            c["bytes_discarded"] += 1  # its start byte; the rest is rescanned
            self._ratelog(logging.WARNING, kind, "%s: bad frame: %s", self.name, m.reason)
        elif kind == KIND_SIGNATURE:
            c["signature_rejects"] += 1
            self._ratelog(logging.WARNING, kind, "%s: rejected a frame with a bad signature or replayed "
                          "timestamp (sysid=%d compid=%d)", self.name, *_src(m.data))
        elif kind == KIND_UNSIGNED:
            c["unsigned_rejected"] += 1
            self._ratelog(logging.WARNING, kind, "%s: rejected an unsigned frame (msgid=%d sysid=%d compid=%d)",
                          self.name, _msgid(m.data), *_src(m.data))

    # --- link down / reopen ---

    def _lost(self, reason: str) -> None:
        with self._lock:
            if not self._connected:
                return
            self._connected = False
            self._c["link_down_events"] += 1
            self._close_transport()
            self._reset_parser()
            self._backoff = self._reconnect_min_s
            self._next_reopen = time.monotonic() + self._backoff
            logger.warning("%s: link down (%s)%s", self.name, reason,
                           "; will try to reopen" if self.reconnectable else "")

    def _note_down(self, reason: str) -> None:
        """For transports that manage their own reconnection (TCP server): count a link-down event."""
        self._c["link_down_events"] += 1
        self._reset_parser()
        logger.warning("%s: link down (%s)", self.name, reason)

    def _note_reconnect(self, what: str) -> None:
        self._c["reconnects"] += 1
        logger.info("%s: reconnected (%s)", self.name, what)

    def _try_reopen(self) -> None:
        with self._lock:
            try:
                self._open_transport()
            except (OSError, LinkError) as err:
                self._close_transport()
                self._ratelog(logging.INFO, "reopen", "%s: reopen failed: %s (next try in %.2f s)",
                              self.name, _describe(err), min(self._backoff * 2, self._reconnect_max_s))
                self._backoff = min(self._backoff * 2, self._reconnect_max_s)
                self._next_reopen = time.monotonic() + self._backoff
                return
            self._connected = True
            self._c["reconnects"] += 1
            self._backoff = self._reconnect_min_s
            logger.info("%s: reconnected", self.name)

    def _reset_parser(self) -> None:
        # A partial frame from before the drop must not be glued to bytes after it.
        self._c["bytes_discarded"] += self._mav.clear()

    # --- state ---

    @property
    def stats(self) -> LinkStats:
        c = self._c
        return LinkStats(
            **{k: c[k] for k in ("bytes_in", "bytes_out", "frames_in", "frames_out", "crc_errors",
                                 "unknown_frames", "bytes_discarded", "seq_gaps", "signature_rejects",
                                 "unsigned_rejected", "tx_dropped", "link_down_events", "reconnects",
                                 "tap_errors")},
            arrival=self._arrival.summary.as_dict(),
            seq_gaps_by_component={k: p.seq_gaps for k, p in self._peers.items()},
            last_heard_ns={k: p.last_heard_ns for k, p in self._peers.items()},
            connected=self._connected,
        )

    @property
    def peers(self) -> dict[tuple[int, int], PeerInfo]:
        return {k: PeerInfo(k[0], k[1], p.frames, p.seq_gaps, p.last_seq, p.last_heard_ns,
                            p.last_heartbeat_ns, p.heartbeat) for k, p in self._peers.items()}

    def is_up(self, max_age_s: float = DEFAULT_MAX_AGE_S, peer: tuple[int, int] | None = None) -> bool:
        """True when a peer's (or the given peer's) HEARTBEAT was heard within `max_age_s`."""
        now = time.monotonic()
        peers = [self._peers.get(peer)] if peer is not None else list(self._peers.values())
        return any(p is not None and p.last_heartbeat_mono is not None and now - p.last_heartbeat_mono <= max_age_s
                   for p in peers)

    @property
    def mav(self) -> ArmlinkMAVLink:
        """The link's codec instance (its sysid/compid/seq/signing); for building messages."""
        return self._mav

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url!r} {'open' if self._is_open else 'closed'}>"


def _describe(err: BaseException) -> str:
    if isinstance(err, OSError) and err.errno is not None:
        return f"{errno.errorcode.get(err.errno, err.errno)}: {err.strerror}"
    return str(err) or type(err).__name__


def _src(data) -> tuple[int, int]:
    h = codec.parse_header(data)
    return h.source if h is not None else (-1, -1)


def _msgid(data) -> int:
    h = codec.parse_header(data)
    return h.msgid if h is not None else -1
