"""What every recording sink shares: the `Sink` protocol the daemon records through, its configuration,
its counters and its errors.

Two sinks implement it: `ThreadRecorder` (armbridge.recorder.thread: the writer on a thread of the caller's
process) and `ProcessRecorder` (armbridge.recorder.process: the writer in a child process, what the daemon
uses). Both hand their messages to the one MCAP writer core, `armbridge.recorder.writer.RecordingWriter`.
tests/test_recorder_contract.py holds both to this contract.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import functools
import logging
import threading
import time
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

MiB = 1024 * 1024


class RecorderError(Exception):
    """Recording failed or cannot start; the recorder stops, nothing already written is damaged."""


class DiskFullError(RecorderError):
    """The disk is full (ENOSPC) or its free space fell below `min_free_bytes`."""


class OutDirError(RecorderError):
    """The recording folder cannot hold recordings. `reason` is one of OUT_DIR_REASONS; the message
    names the folder, the reason and the detail on one line."""

    def __init__(self, path: Path, reason: str, detail: str = "") -> None:
        super().__init__(f"recording folder {path}: {reason}" + (f" ({detail})" if detail else ""))
        self.path, self.reason, self.detail = Path(path), reason, detail


OUT_DIR_REASONS = ("not a directory", "cannot create", "not writable", "read-only filesystem",
                   "too little free space")


@dataclasses.dataclass
class RecorderConfig:
    """Where and how to record. Sizes in bytes, times in seconds; None disables a rotation trigger."""

    out_dir: Path = Path("logs")
    prefix: str | None = None  # None: UTC start time, e.g. 20261213T201500Z
    rotate_bytes: int | None = 512 * MiB
    rotate_seconds: float | None = 3600.0
    queue_size: int = 65536
    chunk_seconds: float = 0.5  # max age of an open chunk: bounds what a crash can lose
    chunk_bytes: int = 1 * MiB  # uncompressed chunk size that closes a chunk early
    min_free_bytes: int = 64 * MiB  # stop cleanly before the disk is full
    # CPU policy of the recorder process (ProcessRecorder only): "idle" (SCHED_IDLE: runs only on
    # otherwise idle CPU, never delays the control loop; under sustained full load it falls behind,
    # then drops, counted), "batch" (SCHED_BATCH at nice 10: a guaranteed share), "normal" (inherited)
    process_priority: str = "idle"
    # the recorder process's CPUs (empty: inherited). The daemon sets them to the CPUs its control thread
    # is not pinned to: the recorder's chunk compression (~1 ms a chunk) beside the loop delayed the
    # kernel's delivery of the serial port's bytes, which shares the loop's CPU
    cpus: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        self.cpus = tuple(self.cpus)
        if not all(type(c) is int and c >= 0 for c in self.cpus):
            raise ValueError(f"cpus must be CPU numbers (integers >= 0), not {list(self.cpus)}")
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, not {self.queue_size}")
        if not self.chunk_seconds > 0:
            raise ValueError(f"chunk_seconds must be > 0, not {self.chunk_seconds}")
        if self.chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1, not {self.chunk_bytes}")
        if self.rotate_bytes is not None and self.rotate_bytes < 1:
            raise ValueError(f"rotate_bytes must be >= 1 or None, not {self.rotate_bytes}")
        if self.rotate_seconds is not None and not self.rotate_seconds > 0:
            raise ValueError(f"rotate_seconds must be > 0 or None, not {self.rotate_seconds}")
        if self.process_priority not in ("idle", "batch", "normal"):
            raise ValueError(f"process_priority must be 'idle', 'batch' or 'normal', "
                             f"not {self.process_priority!r}")
        if self.min_free_bytes < 0:
            raise ValueError(f"min_free_bytes must be >= 0, not {self.min_free_bytes}")
        if self.prefix is not None and (not self.prefix or "/" in self.prefix or self.prefix.startswith(".")):
            raise ValueError(f"prefix must be a plain file name stem, not {self.prefix!r}")


@dataclasses.dataclass(frozen=True)
class RecorderStats:
    """A snapshot of a sink's counters. `written` counts messages that reached the file."""

    enqueued: int
    written: int
    dropped: int  # queue full, recorder closed/failed or not started: never silent
    queue_high_water: int
    bytes_written: int
    files: list[Path]
    current_file: Path | None
    error: str | None
    rejected: int = 0  # messages that could not be encoded as JSON (a caller bug), logged


def check_metadata(metadata: dict, attachments: dict | None) -> tuple[dict, dict]:
    """Validated copies of a recorder's metadata records and attachments (ValueError if malformed)."""
    for name, record in metadata.items():
        if not isinstance(name, str) or not isinstance(record, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in record.items()):
            raise ValueError(f"metadata {name!r} must be a dict[str, str]")
    checked: dict[str, tuple[str, bytes]] = {}
    for name, value in (attachments or {}).items():
        if not (isinstance(value, tuple) and len(value) == 2 and isinstance(value[0], str)
                and isinstance(value[1], (bytes, bytearray, memoryview))):
            raise ValueError(f"attachment {name!r} must be (media_type: str, data: bytes)")
        checked[name] = (value[0], bytes(value[1]))
    return {name: dict(record) for name, record in metadata.items()}, checked


def default_prefix(now: _dt.datetime | None = None) -> str:
    """A UTC timestamp file prefix such as 20261213T201500Z."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    return now.strftime("%Y%m%dT%H%M%SZ")


class DropLog:
    """A sink's drop and rejection messages: every drop is logged, at most once a second (a flood must
    not flood the log as well), the first ten rejections (a caller bug) and every 1000th one at ERROR."""

    def __init__(self, log: logging.Logger, why: str) -> None:
        self.log, self.why = log, why  # why: what makes this sink drop, for the message
        self.logged = 0
        self.last = time.monotonic()

    def rejected(self, name: str, n: int, err: Exception) -> None:
        if n <= 10 or n % 1000 == 0:
            self.log.error("cannot record a %s message (%d rejected so far): %s", name, n, err)

    def poll(self, dropped: int, now: float) -> None:
        """Log the drops since the last report (the first ones at once, then at most once a second)."""
        if dropped != self.logged and (now - self.last >= 1.0 or not self.logged):
            self.log.warning("recorder dropped %d items in the last %.1f s (%s; %d dropped in total)",
                             dropped - self.logged, now - self.last, self.why, dropped)
            self.logged, self.last = dropped, now


@runtime_checkable
class Sink(Protocol):
    """Where the daemon's records go. `write_raw` and `write` never block and never raise for what the
    recording cannot take: they return False for a dropped message (not started, closed, failed, backlog
    full), counted in `stats.dropped` and logged. A programming error (an unknown topic, a direction
    other than rx/tx, raw bytes that are not bytes) raises ValueError / TypeError in the caller. A
    failure (disk full, I/O error, a dead recorder process) stops the recording: `error` is set and
    `on_error(err)` called once; what was written stays readable.

    Sinks that subclass this (through BaseSink) get `tap`, `__enter__` and `__exit__` from it."""

    config: RecorderConfig

    def start(self) -> "Sink":
        """Create the first file (errors raise here: RecorderError, DiskFullError, OutDirError)."""

    def write_raw(self, link: str, direction: str, raw: bytes, t_ns: int, read_id: int | None = None) -> bool:
        """One MAVLink frame received ("rx") or sent ("tx") on `link` at host time `t_ns`, to
        `/mavlink/<direction>/<link>`; read_id: the link's read id, recorded as the MCAP `sequence`
        (None: a per-topic counter)."""

    def write(self, topic: str, log_time_ns: int, message: dict, publish_time_ns: int | None = None,
              critical: bool = False) -> bool:
        """One typed-topic message (a JSON-able dict; `topic` in armbridge.topics.SCHEMAS). critical: the
        reserved lane (safety transitions), taken even when the backlog is full."""

    def flush(self, period_ns: int = 0) -> None:
        """Hand buffered records on, unless the last hand-over was less than `period_ns` ago (call it
        every loop turn)."""

    def rotate(self) -> None:
        """Finish the current part and continue in the next one. Thread- and signal-safe."""

    def close(self, timeout: float | None = None) -> None:
        """Stop accepting, write everything accepted, finish the file (summary, index). Idempotent."""

    @property
    def started(self) -> bool:
        """start() was called."""

    @property
    def stats(self) -> RecorderStats: ...

    @property
    def paths(self) -> list[Path]:
        """Files created so far, in order (the last one may still be open)."""

    @property
    def error(self) -> Exception | None:
        """The error that stopped the recording, or None."""

    def tap(self, link: str) -> Callable[[str, bytes, int, int], bool]:
        """A link tap (armbridge.drivers.link.Link.add_tap) recording every frame of `link` in and out."""
        return functools.partial(self.write_raw, link)

    def __enter__(self):
        if not self.started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class BaseSink(Sink):
    """What both sinks keep alike: the configuration, the caller-side lock and counters, the first
    failure and the owner's `on_error`. A subclass adds its way to the writer core."""

    def __init__(self, config: RecorderConfig, on_error: Callable[[Exception], None] | None,
                 log: logging.Logger, drop_why: str) -> None:
        self.config = config
        self._on_error = on_error
        self._lock = threading.Lock()  # the caller side: the counters, and what the subclass buffers
        self._accepting = False
        self._enqueued = self._dropped = self._rejected = self._high_water = 0
        self._error: Exception | None = None
        self._drops = DropLog(log, drop_why)

    @property
    def error(self) -> Exception | None:
        return self._error

    def _error_text(self) -> str | None:
        err = self._error
        return None if err is None else f"{type(err).__name__}: {err}"

    def _reject_locked(self, name: str, err: Exception) -> None:
        """Count and log a message that cannot be recorded (a caller's bad value); under the lock."""
        self._rejected += 1
        self._dropped += 1  # unrecorded is unrecorded, whatever the reason
        self._drops.rejected(name, self._rejected, err)

    def _failed_locked(self, err: Exception) -> bool:
        """Keep the first failure and stop accepting; under the lock. False if one was kept already."""
        if self._error is not None:
            return False
        self._error = err
        self._accepting = False
        return True

    def _report(self, err: Exception) -> None:
        """Tell the owner; a callback that raises is logged, never passed on into the recorder."""
        if self._on_error is not None:
            try:
                self._on_error(err)
            except Exception:
                self._drops.log.exception("recorder on_error callback raised")
