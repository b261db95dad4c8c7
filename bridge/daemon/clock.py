"""The daemon's one clock: monotonic for every deadline and age, wall time only as a label.

    clock = Clock()                 # time.monotonic_ns and time.time_ns
    clock.host_ns()                 # monotonic ns, offset once so it reads as UTC ns since the epoch

A wall clock can step (NTP, an operator setting the date, a dead RTC battery at boot): a deadline on it
hides a silent link for as long as the step, and an age computed across a step is wrong. So the daemon
reads the wall clock once, at start, and from then on every host time it uses, stamps on frames and
records is `host_ns()`: the monotonic clock shifted by that one offset. Recordings keep readable UTC
labels, replay sees the same times the daemon saw, and a wall-clock step mid-session changes nothing.
Tests inject both functions to step either clock (tests/adversarial).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class Clock:
    mono_ns: Callable[[], int] = time.monotonic_ns
    wall_ns: Callable[[], int] = time.time_ns
    _offset_ns: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._offset_ns = int(self.wall_ns()) - int(self.mono_ns())

    def host_ns(self) -> int:
        """Monotonic host time in ns, labelled as UTC ns since the epoch at the clock's creation."""
        return self.mono_ns() + self._offset_ns

    def utc_label(self) -> str:
        """The wall clock now, ISO 8601 (metadata only, never a deadline)."""
        return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.wall_ns() / 1e9))
