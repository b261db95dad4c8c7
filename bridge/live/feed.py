"""What the control loop hands a live viewer: a Sink-like listener that never blocks the loop.

`LiveFeed` takes the same `write(topic, log_time_ns, message)` calls as the recorder (armbridge.recorder.Sink)
and keeps them in bounded deques: one append per message on the control thread, no lock, no I/O, no
encoding. When a deque is full the oldest message is discarded and counted (`dropped`). A consumer thread
(armbridge.live.foxglove_server) calls `take()` and `decimate()`; `Tee` lets the daemon write every typed
topic once and have it reach both the recording and the feed.

Per-tick topics are decimated by their log time to `rate_hz`; /bridge/state (the safety transitions) and
/link/stats (1 Hz per link) pass whole, and transitions have their own deque (a flood of tick messages
cannot push one out).
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

from armbridge import topics
from armbridge.recorder import RecorderConfig, RecorderStats, Sink

#: topics written once per tick (or paced near it): decimated to rate_hz for a viewer
DECIMATED = frozenset({topics.JOINT_STATE, topics.SETPOINT, topics.PATIENT_SIGNALS, topics.SYNERGY_STATUS,
                       topics.BRIDGE_TIMING, topics.TF})
#: what a live viewer gets: every typed topic of the recording (raw MAVLink frames have no JSON schema)
LIVE_TOPICS = tuple(topics.SCHEMAS)
DEFAULT_RATE_HZ = 30.0
DEFAULT_QUEUE_LEN = 4096


@dataclasses.dataclass(frozen=True)
class LiveStats:
    offered: int      # messages written by the loop
    dropped: int      # discarded because a deque was full (the consumer fell behind): oldest first
    decimated: int    # taken, but inside 1/rate_hz of the last one served on that topic
    served: int       # handed to the viewer side


class LiveFeed:
    """Bounded, drop-oldest hand-over from the control thread to one consumer thread."""

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, queue_len: int = DEFAULT_QUEUE_LEN) -> None:
        if not 0 < rate_hz <= 1000:
            raise ValueError(f"live rate must be within (0, 1000] Hz, got {rate_hz}")
        if queue_len < 1:
            raise ValueError(f"live queue length must be >= 1, got {queue_len}")
        self.period_ns = int(1e9 / rate_hz)
        self._q: collections.deque = collections.deque(maxlen=int(queue_len))
        self._critical: collections.deque = collections.deque(maxlen=256)
        self.offered = self.dropped = self.decimated = self.served = 0
        self._last_ns: dict[str, int] = {}
        self.latest: dict[str, tuple[int, dict]] = {}   # consumer side: the last message served per topic

    # -- control thread ------------------------------------------------------------------------------
    def write(self, topic: str, log_time_ns: int, message: dict, publish_time_ns: int | None = None,
              critical: bool = False) -> bool:
        """O(1), never blocks: the message is queued, or the oldest queued one is dropped for it."""
        q = self._critical if critical or topic == topics.BRIDGE_STATE else self._q
        self.offered += 1
        if len(q) == q.maxlen:
            self.dropped += 1  # deque(maxlen) discards the oldest on append
        q.append((topic, log_time_ns, message))
        return True

    def write_raw(self, link: str, direction: str, raw: bytes, t_ns: int, read_id: int | None = None) -> bool:
        return False  # raw frames are the recording's, not the viewer's (no schema a viewer can decode)

    # -- consumer thread -----------------------------------------------------------------------------
    def take(self) -> list[tuple[str, int, dict]]:
        """Everything queued, transitions first, then decimated: what the viewer should get now."""
        out = []
        for q in (self._critical, self._q):
            while q:
                item = q.popleft()
                if self._keep(item[0], item[1]):
                    out.append(item)
                    self.latest[item[0]] = (item[1], item[2])
        self.served += len(out)
        return out

    def _keep(self, topic: str, t_ns: int) -> bool:
        if topic not in DECIMATED:
            return True
        last = self._last_ns.get(topic)
        if last is not None and 0 <= t_ns - last < self.period_ns:
            self.decimated += 1
            return False
        self._last_ns[topic] = t_ns
        return True

    @property
    def stats(self) -> LiveStats:
        return LiveStats(self.offered, self.dropped, self.decimated, self.served)


class Tee(Sink):
    """The daemon's one record call site reaching the recording (`primary`, may be None: not recording)
    and live listeners. Raw frames reach only the recording (the links' taps are the recorder's own);
    the recording's counters, files and errors are the primary's; a listener's never fault the rig."""

    def __init__(self, primary: Sink | None, *listeners) -> None:
        self.primary = primary
        self.listeners = listeners
        self._config = RecorderConfig()  # what `config` answers when nothing records

    @property
    def config(self) -> RecorderConfig:
        return self.primary.config if self.primary is not None else self._config

    def start(self) -> "Tee":
        if self.primary is not None:
            self.primary.start()
        return self

    def write_raw(self, link, direction, raw, t_ns, read_id=None) -> bool:
        return self.primary.write_raw(link, direction, raw, t_ns, read_id) if self.primary is not None else False

    def write(self, topic, log_time_ns, message, publish_time_ns=None, critical=False) -> bool:
        for listener in self.listeners:
            listener.write(topic, log_time_ns, message, publish_time_ns, critical)
        if self.primary is None:
            return False
        return self.primary.write(topic, log_time_ns, message, publish_time_ns=publish_time_ns, critical=critical)

    def flush(self, period_ns: int = 0) -> None:
        if self.primary is not None:
            self.primary.flush(period_ns)

    def rotate(self) -> None:
        if self.primary is not None:
            self.primary.rotate()

    def close(self, timeout: float | None = None) -> None:
        try:
            if self.primary is not None:
                self.primary.close(timeout)
        finally:
            for listener in self.listeners:
                listener.close()

    @property
    def started(self) -> bool:
        return self.primary.started if self.primary is not None else True

    @property
    def stats(self) -> RecorderStats:
        if self.primary is not None:
            return self.primary.stats
        return RecorderStats(0, 0, 0, 0, 0, [], None, None)

    @property
    def paths(self) -> list[Path]:
        return self.primary.paths if self.primary is not None else []

    @property
    def error(self):
        return self.primary.error if self.primary is not None else None
