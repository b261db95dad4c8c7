"""USB-serial adapters between the simulated UART and the host: when the device's bytes reach the host.

A UART delivers bytes as they cross the line; a USB-serial adapter delivers them in lumps:
- **FTDI** (FT232R and kin): the chip holds received bytes until it has a USB packet's worth (64 bytes
  less 2 status bytes = 62; 510 on high-speed chips) or its latency timer expires, measured from the last
  packet it sent (16 ms by default; ftdi_sio's `/sys/bus/usb-serial/devices/ttyUSBn/latency_timer`).
  While idle it answers the host's polls with status-only packets at each expiry, so the timer runs on
  a grid from the last packet sent.
- **CDC-ACM** (USB-native firmware): bytes written during a USB frame (1 ms at full speed) go out in that
  frame and arrive together at its end.

Only the device -> host direction is shaped (what the host reads); the host's writes reach the device as
before. Real time only: the clock is the monotonic clock. `ShapedTransport` wraps one of the
simulator's transports (armbridge.firmware_sim.transport); the simulator calls `pump()` from its loop and sleeps
at most until the next release.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

from armbridge.firmware_sim.transport import Transport

FTDI_PACKET_BYTES = 62          # 64-byte full-speed packet minus 2 modem-status bytes
FTDI_LATENCY_TIMER_S = 0.016    # the chip's default
USB_FRAME_S = 0.001             # full-speed USB frame (SOF every 1 ms)
MAX_HELD_BYTES = 1 << 16        # beyond this the adapter takes no more (the simulator keeps it queued)


class Delivery:
    """How an adapter releases the bytes written to it: push(), then released(now) when due. Pure."""

    def push(self, data: bytes, now: float) -> None:
        raise NotImplementedError

    def released(self, now: float) -> bytes:
        raise NotImplementedError

    def next_release(self, now: float) -> float:
        """Seconds until bytes held now are released (inf if none are held)."""
        raise NotImplementedError

    @property
    def held(self) -> int:
        raise NotImplementedError

    def clear(self) -> None:
        raise NotImplementedError


class FtdiDelivery(Delivery):
    """Full packets go at once; a partial one when the latency timer expires (timer from the last packet,
    data or status-only, the chip sent)."""

    def __init__(self, latency_timer_s: float = FTDI_LATENCY_TIMER_S, packet_bytes: int = FTDI_PACKET_BYTES,
                 t0: float = 0.0):
        if not (latency_timer_s > 0 and packet_bytes >= 1):
            raise ValueError(f"FTDI latency timer must be > 0 s and packets >= 1 byte, got "
                             f"{latency_timer_s!r}, {packet_bytes!r}")
        self.timer_s, self.packet = float(latency_timer_s), int(packet_bytes)
        self.buf = bytearray()
        self.last_tx = t0

    def _tick_timer(self, now: float) -> float | None:
        """Advance the timer grid to now; the expiry at or before now, or None if it has not expired."""
        if now < self.last_tx + self.timer_s:
            return None
        k = math.floor((now - self.last_tx) / self.timer_s)
        self.last_tx += k * self.timer_s
        return self.last_tx

    def push(self, data: bytes, now: float) -> None:
        if not self.buf:
            self._tick_timer(now)  # idle status packets kept the timer running meanwhile
        self.buf += data

    def released(self, now: float) -> bytes:
        out = b""
        expired = self._tick_timer(now)
        if len(self.buf) >= self.packet:
            n = len(self.buf) // self.packet * self.packet
            out, self.buf = bytes(self.buf[:n]), self.buf[n:]
            self.last_tx = now
        elif expired is not None and self.buf:
            out, self.buf = bytes(self.buf), bytearray()
        return out

    def next_release(self, now: float) -> float:
        if not self.buf:
            return math.inf
        return 0.0 if len(self.buf) >= self.packet else max(0.0, self.last_tx + self.timer_s - now)

    @property
    def held(self) -> int:
        return len(self.buf)

    def clear(self) -> None:
        self.buf.clear()


class CdcDelivery(Delivery):
    """Bytes written during a USB frame arrive at the frame's end (frames on a grid of frame_s)."""

    def __init__(self, frame_s: float = USB_FRAME_S):
        if not frame_s > 0:
            raise ValueError(f"USB frame must be > 0 s, got {frame_s!r}")
        self.frame_s = float(frame_s)
        self.q: deque[tuple[float, bytes]] = deque()
        self._held = 0

    def push(self, data: bytes, now: float) -> None:
        end = (math.floor(now / self.frame_s) + 1) * self.frame_s
        if self.q and self.q[-1][0] == end:
            self.q[-1] = (end, self.q[-1][1] + data)
        else:
            self.q.append((end, bytes(data)))
        self._held += len(data)

    def released(self, now: float) -> bytes:
        out = []
        while self.q and self.q[0][0] <= now:
            out.append(self.q.popleft()[1])
        data = b"".join(out)
        self._held -= len(data)
        return data

    def next_release(self, now: float) -> float:
        return max(0.0, self.q[0][0] - now) if self.q else math.inf

    @property
    def held(self) -> int:
        return self._held

    def clear(self) -> None:
        self.q.clear()
        self._held = 0


@dataclass(frozen=True)
class Adapter:
    """An adapter kind and its settings (SimConfig.adapter, `armbridge sim --adapter`)."""

    kind: str                                  # "ftdi" | "cdc"
    latency_timer_s: float = FTDI_LATENCY_TIMER_S
    packet_bytes: int = FTDI_PACKET_BYTES
    frame_s: float = USB_FRAME_S

    def delivery(self, t0: float) -> Delivery:
        if self.kind == "ftdi":
            return FtdiDelivery(self.latency_timer_s, self.packet_bytes, t0)
        if self.kind == "cdc":
            return CdcDelivery(self.frame_s)
        raise ValueError(f"unknown USB-serial adapter {self.kind!r} (ftdi, cdc)")

    def wrap(self, transport: Transport) -> "ShapedTransport":
        """The hook armbridge.firmware_sim.transport.make_transport calls."""
        return ShapedTransport(transport, self)

    def describe(self) -> str:
        if self.kind == "ftdi":
            return f"FTDI: {self.packet_bytes}-byte packets, latency timer {self.latency_timer_s * 1e3:g} ms"
        return f"CDC-ACM: {self.frame_s * 1e6:g} us USB frames"


class ShapedTransport(Transport):
    """A transport whose writes reach the host as the adapter releases them (`pump()`)."""

    def __init__(self, inner: Transport, adapter: Adapter, clock=time.monotonic):
        self.inner, self.adapter, self._clock = inner, adapter, clock
        self.delivery = adapter.delivery(clock())
        self._out = b""  # released but not yet taken by the OS (a full PTY buffer)
        self.released_bytes = 0
        self.releases = 0

    @property
    def device(self) -> str:
        return self.inner.device

    @property
    def peer_generation(self) -> int:
        return self.inner.peer_generation

    def open(self) -> str:
        return self.inner.open()

    def close(self) -> None:
        self.delivery.clear()  # what the adapter held is lost with the line
        self._out = b""
        self.inner.close()

    def fds(self) -> list[int]:
        return self.inner.fds()

    def read(self, max_bytes: int) -> bytes:
        return self.inner.read(max_bytes)

    def write(self, data: bytes) -> int:
        room = MAX_HELD_BYTES - self.delivery.held - len(self._out)
        if room <= 0:
            return 0
        data = data[:room]
        self.delivery.push(data, self._clock())
        self.pump()
        return len(data)

    def pump(self) -> float:
        """Hand the host what is due; seconds until the next release (inf: nothing held)."""
        now = self._clock()
        data = self.delivery.released(now)
        if data:
            self.releases += 1
            self.released_bytes += len(data)
            self._out += data
        if self._out:
            w = self.inner.write(self._out)
            self._out = self._out[max(w, 0):]
            if self._out:
                return 0.001  # the host is not reading: try again soon
        return self.delivery.next_release(now)
