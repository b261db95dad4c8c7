"""Bursty delivery, detected from a link's inter-arrival statistics (pure; no I/O, no clock of its own).

A device that streams one state per period reaches the host one period apart, a frame or two (state,
transducer) per read. A USB-serial adapter that holds bytes back delivers them in lumps: an FTDI chip
at its 16 ms latency-timer default hands over ~16 ms of stream at once, a CDC-ACM device a USB frame's
worth (1 ms). So: many frames per read, reads a burst period apart. The link feeds `ArrivalMonitor`
once per read that delivered bytes (drivers/link.py); `armbridge analyze` feeds the same `classify`
with the figures of a recording's raw frames (their read ids).

`classify` sees lumps when, over the last reads (at least MIN_READS), the median read carried at
least BURST_FRAMES frames and the median gap between reads is at least BURST_MIN_GAP_US: a host that is
merely late now and then reads several periods at once only now and then, which moves neither median.
A host that is late all the time (no CPU for its reading thread) reads lumps too; what tells it from an
adapter is the time the reading thread waited for a CPU (its run-queue wait, which the link reads from
/proc/thread-self/schedstat about once a second): at least HOST_LATE_SHARE of the gap between reads,
and the lumps are this host's doing (cause "host"), else the link's (cause "adapter", `bursty`).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import asdict, dataclass

WINDOW_READS = 512          # the reads the statistics are taken over
SUMMARY_EVERY_READS = 128   # how often the online summary is recomputed
MIN_READS = 64
BURST_FRAMES = 3.0          # median frames per read at or above this: frames come in lumps
BURST_MIN_GAP_US = 500.0    # ... a lump at least this far apart (a 2 kHz stream read per frame is not bursty)
HOST_LATE_SHARE = 0.25      # run-queue wait per read at least this share of the gap: the host is late


@dataclass(frozen=True)
class ArrivalSummary:
    reads: int                       # reads (with bytes) the figures are over
    gap_p50_us: float | None         # median time between consecutive reads
    gap_p90_us: float | None
    frames_per_read_p50: float | None
    bytes_per_read_p50: float | None
    bursty: bool                     # the link delivers in lumps (cause "adapter")
    burst_ms: float | None           # the lump period (median gap) when lumps are seen
    message: str                     # what it means, "" when there are no lumps
    run_wait_per_read_us: float | None = None  # the reading thread's run-queue wait per read (None: unknown)
    cause: str = ""                  # "adapter", "host" (lumps of this host's own lateness) or ""

    def as_dict(self) -> dict:
        return asdict(self)


def _median(xs) -> float | None:
    return _pct(xs, 50)


def _pct(xs, p: float) -> float | None:
    s = sorted(xs)
    if not s:
        return None
    k = (len(s) - 1) * p / 100.0
    lo = int(k)
    hi = min(lo + 1, len(s) - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (k - lo))


def latency_timer_path(device: str | None) -> str:
    """The sysfs latency timer of a USB-serial device (its tty name; ttyUSBn when it is not one)."""
    name = os.path.basename(os.path.realpath(device)) if device else ""
    return f"/sys/bus/usb-serial/devices/{name if name.startswith('ttyUSB') else 'ttyUSBn'}/latency_timer"


def classify(reads: int, gap_p50_us: float | None, frames_per_read_p50: float | None,
             device: str | None = None, run_wait_per_read_us: float | None = None) -> tuple[str, float | None, str]:
    """(cause "adapter" | "host" | "", lump period in ms, what it means) from the arrival figures. Pure."""
    if reads < MIN_READS or gap_p50_us is None or frames_per_read_p50 is None:
        return "", None, ""
    if frames_per_read_p50 < BURST_FRAMES or gap_p50_us < BURST_MIN_GAP_US:
        return "", None, ""
    ms = gap_p50_us / 1e3
    if run_wait_per_read_us is not None and run_wait_per_read_us >= HOST_LATE_SHARE * gap_p50_us:
        return "host", ms, (f"frames pile up ~{ms:.1f} ms apart ({frames_per_read_p50:g} frames a read) because this "
                            f"host reads late: its reading thread waited {run_wait_per_read_us / 1e3:.1f} ms a read "
                            "for a CPU (CPU contention or scheduling on this host, not the link)")
    head = f"frames arrive in bursts of ~{ms:.0f} ms ({frames_per_read_p50:g} frames a read)" if ms >= 1.5 else \
        f"frames arrive in bursts of ~{ms:.1f} ms ({frames_per_read_p50:g} frames a read)"
    if 8.0 <= ms <= 24.0:
        why = ("is the adapter's latency timer at its 16 ms default? set it to 1 ms "
               f"(echo 1 > {latency_timer_path(device)}, or low_latency=1 on the serial link URL)")
    elif ms <= 1.5:
        why = "a CDC-ACM device's 1 ms USB frames, or an adapter holding bytes for a frame: up to 1 ms added per state"
    else:
        why = ("something between the device and this host holds bytes back (a USB-serial adapter's "
               f"latency timer or packet size: {latency_timer_path(device)}; a relay)")
    return "adapter", ms, f"{head}: {why}"


def summarize(gaps_us, frames, nbytes, device: str | None = None,
              run_wait_per_read_us: float | None = None) -> ArrivalSummary:
    """The summary of one window of reads (gaps between reads in µs, frames and bytes per read)."""
    n = len(frames)
    g50, f50 = _median(gaps_us), _median(frames)
    cause, ms, msg = classify(n, g50, f50, device, run_wait_per_read_us)
    return ArrivalSummary(n, g50, _pct(gaps_us, 90), f50, _median(nbytes), cause == "adapter", ms, msg,
                          run_wait_per_read_us, cause)


class ArrivalMonitor:
    """Online (the link's): fed once per read with bytes; `summary` is recomputed every SUMMARY_EVERY_READS
    reads (or every second of the link's clock, once MIN_READS are in) over the last WINDOW_READS. `on_read` returns the summary the first time lumps of a cause are seen (for
    the link to log each once), else None. The link calls its halves: `record` per read, `update` when
    due and its reader is idle (a recompute between a read and its frames delayed that tick's set-point
    by ~0.45 ms at 1 kHz, every 128th read)."""

    def __init__(self, device=None, run_wait_ns=None) -> None:
        self.device = device  # the device path, or a callable giving it (it may change on reopen)
        # a callable: the reading thread's cumulative run-queue wait, ns (None: unknown); the link's
        self.run_wait_ns = run_wait_ns
        self._wait0: tuple[int, int] | None = None  # (reads, wait ns) at the previous summary
        self._win: deque[tuple[int, int, int]] = deque(maxlen=WINDOW_READS)  # (gap ns, frames, bytes)
        self._last_ns: int | None = None
        self._n = 0
        self._next_n = SUMMARY_EVERY_READS   # recompute at this read count ...
        self._next_ns = 0                    # ... or at this time, whichever comes first
        self.summary = ArrivalSummary(0, None, None, None, None, False, None, "")
        self.reported: set[str] = set()

    def on_read(self, t_ns: int, n_bytes: int, n_frames: int) -> ArrivalSummary | None:
        """`record` and, when due, `update`."""
        return self.update() if self.record(t_ns, n_bytes, n_frames) else None

    def record(self, t_ns: int, n_bytes: int, n_frames: int) -> bool:
        """One read (on every read of the control loop: a tuple append and two comparisons, ~1 µs); True
        when the summary is due: `update` then, at a moment the reader can spare (the link: when idle)."""
        last, self._last_ns = self._last_ns, t_ns
        if last is None:
            self._next_ns = t_ns + 1_000_000_000
            return False
        self._win.append((t_ns - last, n_frames, n_bytes))
        self._n += 1
        return not (self._n < self._next_n and (t_ns < self._next_ns or len(self._win) < MIN_READS))

    def update(self) -> ArrivalSummary | None:
        """Recompute the summary over the window (sorts, the run-queue wait: ~0.1 ms, up to 1 ms on a
        loaded machine); the summary the first time lumps of a cause are seen, else None."""
        self._next_n = self._n + SUMMARY_EVERY_READS
        self._next_ns = (self._last_ns or 0) + 1_000_000_000
        if not self._win:
            return None
        gaps, frames, nbytes = zip(*self._win)
        wait_us = None
        w = self.run_wait_ns() if self.run_wait_ns is not None else None
        if w is not None:
            if self._wait0 is not None and self._n > self._wait0[0]:
                wait_us = (w - self._wait0[1]) / (self._n - self._wait0[0]) / 1e3
            self._wait0 = (self._n, w)
        self.summary = summarize([g / 1e3 for g in gaps], frames, nbytes,
                                 self.device() if callable(self.device) else self.device, wait_us)
        cause = self.summary.cause
        if cause and cause not in self.reported:  # each cause once
            self.reported.add(cause)
            return self.summary
        return None
