"""A man-in-the-middle relay for tests: two real endpoints, every frame parsed, logged and (if told)
attacked on its way.

    sim side                 relay (a thread)                  daemon side
    the simulator's PTY  <-> parse (pymavlink, generated) <->  a fresh PTY pair (the daemon opens the
    (or any fd)              log, attacks, forward raw         slave path) or a UDP socket

The attacker's view of the bytes is pymavlink's own generated parser (`armbridge.drivers.armlink.MAVLink` with
robust parsing), never the host's fast codec (`armbridge.drivers.codec`): a defect in the host's framing must
not hide the same defect in the attacker. Every byte read is forwarded exactly once unless an attack
says otherwise: valid frames one by one (`get_msgbuf()`), junk as the bad-data chunks pymavlink cuts.

Directions: `TO_DAEMON` (simulator -> daemon: joint state, transducer, status, heartbeats) and
`TO_SIM` (daemon -> simulator: set-points, commands). Both logs (`seen`: what arrived, `sent`: what the
relay emitted) carry monotonic and wall times, so a test asserts from the wire.

Attacks are small objects called for every frame of their direction; they return None (not mine:
forward unchanged) or a list of `Emit`s (empty: drop). Their window is in *scenario* seconds: the
device time of the simulator's stream since its first joint state, so an attack lands at the same
point of a scripted movement however loaded the machine is.
"""

from __future__ import annotations

import errno
import heapq
import itertools
import math
import os
import random
import select
import socket
import termios
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Callable

from armbridge.drivers import armlink
from armbridge.drivers.names import HOST, MOTOR_CONTROLLER as CONTROLLER, TRANSDUCER_BOARD as BOARD

TO_DAEMON = "to_daemon"
TO_SIM = "to_sim"


def parser() -> armlink.MAVLink:
    """pymavlink's generated parser, robust: junk comes back as BAD_DATA chunks, nothing raises."""
    mav = armlink.MAVLink(None, 255, 0)
    mav.robust_parsing = True
    return mav


def decode_frames(data: bytes) -> list:
    """Every message (or BAD_DATA) in `data`, with the generated parser."""
    return parser().parse_buffer(bytes(data)) or []


@dataclass
class Frame:
    """One frame (or junk chunk) the relay saw or emitted."""

    t_ns: int                 # time.monotonic_ns() at the relay
    wall_ns: int              # time.time_ns() at the relay (comparable with the daemon's recording)
    direction: str
    raw: bytes
    type: str                 # message name, or BAD_DATA
    src: tuple | None         # (sysid, compid); None for junk
    seq: int | None           # MAVLink header seq
    msg: object = None        # the decoded message (None for junk)
    tag: str = "forward"      # for `sent`: forward, drop, repeat, replay, forge, inject, delay, corrupt, ...
    scenario_s: float = math.nan   # the scenario time the relay had reached

    @property
    def valid(self) -> bool:
        """A frame of the dialect with a good CRC (pymavlink passes unknown ids through as UNKNOWN_<id>:
        their CRC cannot be checked, the daemon discards them)."""
        return self.msg is not None and not self.type.startswith("UNKNOWN")


@dataclass
class Emit:
    raw: bytes
    tag: str
    delay_s: float = 0.0


def _frame(m, direction: str, t_ns: int, wall_ns: int, tag: str = "forward", scenario_s: float = math.nan) -> Frame:
    if m.get_type() == "BAD_DATA":
        return Frame(t_ns, wall_ns, direction, bytes(m.data), "BAD_DATA", None, None, None, tag, scenario_s)
    h = m.get_header()
    return Frame(t_ns, wall_ns, direction, bytes(m.get_msgbuf()), m.get_type(), (h.srcSystem, h.srcComponent),
                 h.seq, m, tag, scenario_s)


def repack(msg, src: tuple, header_seq: int, **fields) -> bytes:
    """The frame of `msg` with some fields replaced, packed as `src` with `header_seq`: a valid CRC,
    what any third party on the line can produce (no signature: it has no key)."""
    cls = type(msg)
    values = {name: getattr(msg, name) for name in cls.fieldnames}
    values.update(fields)
    new = cls(**values)
    mav = armlink.MAVLink(None, src[0], src[1])
    mav.seq = header_seq & 0xFF
    return bytes(new.pack(mav, force_mavlink1=False))


def pack_as(msg, src: tuple, seq: int = 0) -> bytes:
    """A new message packed as `src` (a forged or injected frame, valid CRC, unsigned)."""
    mav = armlink.MAVLink(None, src[0], src[1])
    mav.seq = seq & 0xFF
    return bytes(msg.pack(mav, force_mavlink1=False))


# -- endpoints -------------------------------------------------------------------------------------
class _FdEnd:
    """A PTY side: nonblocking fd, writes queued when the other end is not reading."""

    def __init__(self, fd: int, keep: list[int] | None = None):
        self.fd = fd
        self.keep = keep or []
        self.out = bytearray()
        self.closed = False

    def fileno(self) -> int:
        return self.fd

    def read(self) -> bytes:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return b""
        except OSError as err:
            if err.errno == errno.EIO:   # the far end is not open (yet, or any more)
                return b""
            raise
        return data

    def write(self, data: bytes) -> None:
        self.out += data
        self.flush()

    def flush(self) -> None:
        while self.out:
            try:
                n = os.write(self.fd, self.out)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                if err.errno in (errno.EIO, errno.EAGAIN):
                    return
                raise
            del self.out[:n]

    def close(self) -> None:
        for fd in [self.fd] + self.keep:
            try:
                os.close(fd)
            except OSError:
                pass
        self.closed = True


class _UdpEnd:
    """A UDP side: bound socket, replies to the last sender (the daemon's `udp://HOST:PORT` link)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.peer = None
        self.out = bytearray()

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data, self.peer = self.sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        return data

    def write(self, data: bytes) -> None:
        if self.peer is None:
            return
        for i in range(0, len(data), 1024):
            try:
                self.sock.sendto(data[i:i + 1024], self.peer)
            except (BlockingIOError, ConnectionRefusedError):
                pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.sock.close()


def _open_device(path: str) -> _FdEnd:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd, termios.TCSANOW)   # not TCSAFLUSH: keep what the device already sent
    return _FdEnd(fd)


def _new_pty() -> tuple[_FdEnd, str]:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    # the relay keeps the slave open too: no EIO on the master before the daemon opens the path
    return _FdEnd(master, keep=[slave]), os.ttyname(slave)


# -- attacks ---------------------------------------------------------------------------------------
@dataclass
class Attack:
    """Base: matches a direction, message types and a scenario-time window [start_s, end_s)."""

    types: tuple = ()
    start_s: float = 0.0
    end_s: float = math.inf
    direction: str = TO_DAEMON
    hits: int = 0

    def wants(self, relay: "Relay", f: Frame) -> bool:
        return (f.direction == self.direction and (not self.types or f.type in self.types)
                and self.start_s <= relay.scenario_s < self.end_s)

    def apply(self, relay: "Relay", f: Frame) -> list[Emit] | None:
        raise NotImplementedError


@dataclass
class Drop(Attack):
    """Drop matching frames (probability p, seeded)."""

    p: float = 1.0
    seed: int = 1

    def __post_init__(self):
        self._rng = random.Random(self.seed)

    def apply(self, relay, f):
        if self.p >= 1.0 or self._rng.random() < self.p:
            return []
        return None


@dataclass
class Repeat(Attack):
    """A frozen input: every matching frame is replaced by the last one seen before the window, byte for
    byte (same seq, same device time, same CRC)."""

    def apply(self, relay, f):
        last = relay.last_before_window(f.direction, f.type, f.src, self)
        return None if last is None else [Emit(last.raw, "repeat")]


@dataclass
class Replay(Attack):
    """Replace matching frames by the frame of the same type and source seen `lag_s` earlier (scenario
    time): old but once-valid data, byte for byte."""

    lag_s: float = 0.5

    def apply(self, relay, f):
        old = relay.seen_at(f.direction, f.type, f.src, relay.scenario_s - self.lag_s)
        return None if old is None else [Emit(old.raw, "replay")]


@dataclass
class Reorder(Attack):
    """Swap matching frames in pairs: the second goes out first."""

    def __post_init__(self):
        self._held: Frame | None = None

    def apply(self, relay, f):
        if self._held is None:
            self._held = f
            return []
        held, self._held = self._held, None
        return [Emit(f.raw, "reorder"), Emit(held.raw, "reorder")]


@dataclass
class Delay(Attack):
    """Hold matching frames back by `delay_s` (wall time)."""

    delay_s: float = 0.2

    def apply(self, relay, f):
        return [Emit(f.raw, "delay", self.delay_s)]


@dataclass
class Rewrite(Attack):
    """Forge: the matching frame re-packed with hostile field values and a valid CRC, under its own
    source ids and header seq. `fields(msg, relay) -> dict` gives the replaced fields."""

    fields: Callable = None
    tag: str = "forge"

    def apply(self, relay, f):
        new = self.fields(f.msg, relay)
        if new is None:
            return None
        return [Emit(repack(f.msg, f.src, f.seq, **new), self.tag)]


@dataclass
class Corrupt(Attack):
    """Flip one byte in matching frames (probability p, seeded): a bad CRC the daemon must discard."""

    p: float = 1.0
    seed: int = 1

    def __post_init__(self):
        self._rng = random.Random(self.seed)

    def apply(self, relay, f):
        if self._rng.random() >= self.p:
            return None
        raw = bytearray(f.raw)
        i = self._rng.randrange(10, len(raw))   # inside payload or CRC: the frame keeps its length
        raw[i] ^= 1 << self._rng.randrange(8)
        return [Emit(bytes(raw), "corrupt")]


@dataclass
class Also(Attack):
    """Forward the frame, then emit extra frames made by `extra(msg, relay) -> list[bytes]`."""

    extra: Callable = None
    tag: str = "inject"

    def apply(self, relay, f):
        return [Emit(f.raw, "forward")] + [Emit(b, self.tag) for b in self.extra(f.msg, relay)]


# -- the relay ------------------------------------------------------------------------------------
class Relay:
    """`Relay(sim_device).start()`; the daemon's link URL is `relay.daemon_url`. `stop()` joins."""

    def __init__(self, sim_device: str, daemon_side: str = "pty", attacks: list[Attack] | None = None):
        self.sim = _open_device(sim_device) if not sim_device.startswith("udp://") else None
        if self.sim is None:
            raise ValueError("the sim side is a PTY path")
        if daemon_side == "pty":
            self.daemon, self.daemon_url = _new_pty()
        elif daemon_side == "udp":
            self.daemon = _UdpEnd()
            self.daemon_url = "udp://127.0.0.1:%d" % self.daemon.sock.getsockname()[1]
        else:
            raise ValueError(daemon_side)
        self.attacks: list[Attack] = list(attacks or [])
        self.seen: list[Frame] = []
        self.sent: list[Frame] = []
        self.scenario_s = -math.inf       # device time of the sim's stream since its first joint state
        self._t0_usec: int | None = None
        self._parsers = {TO_DAEMON: parser(), TO_SIM: parser()}
        self._last: dict = {}              # (direction, type, src) -> Frame, last seen
        self._history: dict = {}           # (direction, type, src) -> [Frame], for replay
        self._window_last: dict = {}       # (attack id, key) -> the frame frozen by a Repeat
        self._delayed: list = []           # heap of (due monotonic ns, n, direction, Emit)
        self._n = itertools.count()
        self._inbox: list = []
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mitm-relay", daemon=True)
        self.error: BaseException | None = None
        self._introduced = False

    # -- control (any thread) -------------------------------------------------------------------------
    def start(self) -> "Relay":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        self._thread.join(5)
        for end in (self.sim, self.daemon):
            end.close()
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        if self.error is not None:
            raise self.error

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def add(self, attack: Attack) -> None:
        with self._lock:
            self.attacks.append(attack)

    def inject(self, direction: str, frames: list[bytes], tag: str = "inject", decode: bool = True) -> None:
        """Send frames (bytes) toward one side as soon as possible, logged in `sent`. decode=False logs
        them undecoded (type "RAW"): a flood of thousands a second, decoded here, would spend this
        process's CPU (which the relay and an in-process simulator need) on the harness, not the attack."""
        with self._lock:
            self._inbox.append((direction, list(frames), tag, decode))
        os.write(self._wake_w, b"x")

    def next_seq(self, src: tuple) -> int:
        """The header seq a forged frame from `src` needs to look in sequence (last seen + 1)."""
        return (self.last_seq(src) + 1) & 0xFF

    def last_seq(self, src: tuple) -> int:
        best = None
        for (_, _, s), f in list(self._last.items()):
            if s == src and (best is None or f.t_ns > best.t_ns):
                best = f
        return -1 if best is None else best.seq

    def last(self, direction: str, type_: str, src: tuple | None = None) -> Frame | None:
        for (d, t, s), f in list(self._last.items()):
            if d == direction and t == type_ and (src is None or s == src):
                return f
        return None

    def seen_at(self, direction: str, type_: str, src, scenario_s: float) -> Frame | None:
        """The newest frame of that kind seen at or before scenario time `scenario_s`."""
        hist = self._history.get((direction, type_, src), [])
        for f in reversed(hist):
            if f.scenario_s <= scenario_s:
                return f
        return None

    def last_before_window(self, direction, type_, src, attack) -> Frame | None:
        key = (id(attack), direction, type_, src)
        if key not in self._window_last:
            self._window_last[key] = self._last.get((direction, type_, src))
        return self._window_last[key]

    # -- the thread -----------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            ends = {self.sim.fileno(): (self.sim, TO_DAEMON), self.daemon.fileno(): (self.daemon, TO_SIM)}
            while not self._stop.is_set():
                timeout = 0.05
                if self._delayed:
                    timeout = max(0.0, min(timeout, (self._delayed[0][0] - time.monotonic_ns()) / 1e9))
                wfds = [e.fileno() for e in (self.sim, self.daemon) if e.out]
                r, _, _ = select.select(list(ends) + [self._wake_r], wfds, [], timeout)
                for fd in r:
                    if fd == self._wake_r:
                        try:
                            os.read(self._wake_r, 4096)
                        except BlockingIOError:
                            pass
                        continue
                    end, direction = ends[fd]
                    data = end.read()
                    if data:
                        self._on_bytes(direction, data)
                self._drain_inbox()
                self._release_delayed()
                self.sim.flush()
                self.daemon.flush()
        except BaseException as err:  # surfaced by stop()
            self.error = err

    def _out_end(self, direction: str):
        return self.daemon if direction == TO_DAEMON else self.sim

    def _on_bytes(self, direction: str, data: bytes) -> None:
        t, w = time.monotonic_ns(), time.time_ns()
        for m in self._parsers[direction].parse_buffer(data) or []:
            f = _frame(m, direction, t, w, "seen", self.scenario_s)
            if f.valid and f.src == CONTROLLER and f.type == "ARM_JOINT_STATE" and direction == TO_DAEMON:
                if self._t0_usec is None:
                    self._t0_usec = f.msg.time_usec
                # only a real frame moves scenario time (attacks may rewrite what goes out)
                self.scenario_s = (f.msg.time_usec - self._t0_usec) / 1e6
                f.scenario_s = self.scenario_s
            self.seen.append(f)
            if direction == TO_SIM and not self._introduced and f.valid:
                self._introduce()
            emits = None
            with self._lock:
                attacks = list(self.attacks)
            if f.valid:
                for a in attacks:
                    if a.wants(self, f):
                        emits = a.apply(self, f)
                        if emits is not None:
                            a.hits += 1
                            break
            if f.valid:
                key = (direction, f.type, f.src)
                self._last[key] = f
                self._history.setdefault(key, []).append(f)
            if emits is None:  # the common case: forward unchanged, the decoded frame reused
                self.sent.append(Frame(f.t_ns, f.wall_ns, direction, f.raw, f.type, f.src, f.seq, f.msg,
                                       "forward", f.scenario_s))
                self._out_end(direction).write(f.raw)
                continue
            if not emits:
                self._log_sent(f.raw, direction, "drop", t, w, written=False)
            for e in emits:
                if e.delay_s > 0:
                    heapq.heappush(self._delayed, (t + int(e.delay_s * 1e9), next(self._n), direction, e))
                else:
                    self._emit(direction, e.raw, e.tag)

    def _introduce(self) -> None:
        """The daemon has spoken for the first time, so its link is open: deliver the simulator's last
        HEARTBEATs (its real frames, byte for byte, tagged "introduce"). Devices beat at 1 Hz, and the
        ones sent before the daemon opened its end were lost: without this the daemon would wait up to a
        second to know its peers, and every session would be that much longer."""
        self._introduced = True
        for src in (CONTROLLER, BOARD):
            hb = self._last.get((TO_DAEMON, "HEARTBEAT", src))
            if hb is not None:
                self._emit(TO_DAEMON, hb.raw, "introduce")

    def _emit(self, direction: str, raw: bytes, tag: str, decode: bool = True) -> None:
        if decode:
            self._log_sent(raw, direction, tag, time.monotonic_ns(), time.time_ns())
        else:
            self.sent.append(Frame(time.monotonic_ns(), time.time_ns(), direction, bytes(raw), "RAW", None, None,
                                   None, tag, self.scenario_s))
        self._out_end(direction).write(raw)

    def _log_sent(self, raw, direction, tag, t, w, written: bool = True) -> None:
        ms = decode_frames(raw)
        if len(ms) == 1:
            f = _frame(ms[0], direction, t, w, tag if written else "drop", self.scenario_s)
        else:  # a partial or a multi-frame chunk: keep the bytes
            f = Frame(t, w, direction, bytes(raw), "BAD_DATA" if not ms else "MULTI", None, None, None,
                      tag if written else "drop", self.scenario_s)
        self.sent.append(f)

    def _drain_inbox(self) -> None:
        with self._lock:
            inbox, self._inbox = self._inbox, []
        for direction, frames, tag, decode in inbox:
            for raw in frames:
                self._emit(direction, raw, tag, decode)

    def _release_delayed(self) -> None:
        now = time.monotonic_ns()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, direction, e = heapq.heappop(self._delayed)
            self._emit(direction, e.raw, e.tag)

    # -- queries for tests ----------------------------------------------------------------------------
    def frames(self, log: str = "sent", direction: str | None = None, type_: str | None = None,
               src: tuple | None = None, tags: tuple | None = None) -> list[Frame]:
        out = []
        for f in (self.sent if log == "sent" else self.seen):
            if direction and f.direction != direction:
                continue
            if type_ and f.type != type_:
                continue
            if src and f.src != src:
                continue
            if tags and f.tag not in tags:
                continue
            out.append(f)
        return out

    def setpoints(self) -> list[Frame]:
        """ARM_SETPOINT frames the daemon put on the wire (toward the simulator), in order."""
        return self.frames("seen", TO_SIM, "ARM_SETPOINT", HOST)


def raw_frame(msgid: int, payload: bytes, src: tuple, seq: int = 0, crc_extra: int | None = None) -> bytes:
    """A MAVLink 2 frame built by hand (any length, any id), CRC with `crc_extra` (the dialect's for a
    known id; 0 for an unknown one): the very long, very short and unknown frames no packer makes."""
    if crc_extra is None:
        cls = armlink.mavlink_map.get(msgid)
        crc_extra = cls.crc_extra if cls is not None else 0
    hdr = bytes([0xFD, len(payload), 0, 0, seq & 0xFF, src[0], src[1],
                 msgid & 0xFF, (msgid >> 8) & 0xFF, (msgid >> 16) & 0xFF])
    crc = armlink.x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([crc_extra]))
    return hdr + payload + crc.crc.to_bytes(2, "little")
