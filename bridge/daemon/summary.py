"""What a run of the daemon did: counts, faults, the latency distribution (the demo's summary, the exit
line of `armbridge run`, tests)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class DaemonSummary:
    """What a run did, for the demo's summary and for tests."""

    duration_s: float = 0.0
    ticks: int = 0
    active_ticks: int = 0
    latency: "LatencyHistogram" = field(default_factory=lambda: LatencyHistogram())
    late_ticks: int = 0
    coalesced_states: int = 0  # joint states skipped because a newer one was already queued
    stale_rejects: dict = field(default_factory=dict)  # stream -> {verdict: count} (armbridge.daemon.monitor)
    rate_limited: int = 0      # operator commands dropped by the per-link rate limit
    wrist_path_m: float = 0.0
    mode_changes: int = 0
    transitions: list = field(default_factory=list)  # (state, previous, event, reason)
    faults: list = field(default_factory=list)       # reasons
    recording: list = field(default_factory=list)    # paths
    recorder_dropped: int = 0
    recorder_high_water: int = 0
    recorder_error: str | None = None
    final_state: str = ""
    commands_refused: int = 0    # COMMAND_LONGs to the daemon refused (not an operator, source not allowed)
    unsigned_ignored: int = 0    # unsigned frames let through for liveness while signing is on: drove nothing

    def latency_percentiles_us(self) -> tuple[float, float, float]:
        h = self.latency
        return (h.percentile_us(50), h.percentile_us(99), h.max_ns / 1e3 if h.count else math.nan)


class LatencyHistogram:
    """Receive -> send latencies in 1 µs bins up to 50 ms (and an overflow bin): constant memory over a
    run of any length, percentiles exact to the bin (the recording keeps every tick's exact value)."""

    BINS = 50_000

    def __init__(self):
        self.counts = np.zeros(self.BINS + 1, dtype=np.int64)
        self.count = 0
        self.max_ns = 0

    def add(self, latency_ns: int) -> None:
        b = latency_ns // 1000
        self.counts[b if 0 <= b < self.BINS else self.BINS] += 1
        self.count += 1
        if latency_ns > self.max_ns:
            self.max_ns = latency_ns

    def percentile_us(self, p: float) -> float:
        if not self.count:
            return math.nan
        rank = int(math.ceil(p / 100.0 * self.count))
        b = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1)))
        return float(b) + 0.5 if b < self.BINS else self.max_ns / 1e3
