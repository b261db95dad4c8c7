"""The thread sink: the MCAP writer core on a thread of the caller's process.

The caller's `write_raw()` / `write()` only append a small tuple to a bounded queue (never touching
disk, never encoding JSON); the recorder thread encodes and hands each message to the writer core
(`armbridge.recorder.writer.RecordingWriter`: chunks, zstd, fsync, rotation, free-space checks, ENOSPC
transactions). Used where a child process is not worth it: replay's what-if recordings, tests, benches.
The daemon uses the process sink (armbridge.recorder.process), whose writing shares none of the control
loop's GIL.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from pathlib import Path
from typing import Callable

from armbridge import topics
from armbridge.recorder.sink import BaseSink, RecorderConfig, RecorderError, RecorderStats
from armbridge.recorder.writer import RecordingWriter

log = logging.getLogger(__name__)

BATCH = 256  # items written between two looks at the clock; then the thread yields the GIL


class ThreadRecorder(BaseSink):
    """Records raw MAVLink frames and typed topics to MCAP on its own thread.

    `write_raw()` and `write()` are cheap and never block on disk: they append a small tuple to a
    bounded queue and return False when the item was dropped (queue full, not started, closed, or the
    recording failed); every drop is counted in `stats.dropped` and logged (rate-limited). A message dict
    passed to `write()` belongs to the recorder from then on: the caller must not mutate it; one that
    cannot be encoded is rejected on the recorder thread (counted in `stats.rejected` and `dropped`).

    A failure (disk full, free space below `min_free_bytes`, any I/O error) stops the recording: the
    error is logged at ERROR, kept in `error`, `on_error(err)` is called once (on the recorder thread),
    the current file is finished if possible and otherwise left recoverable by `armbridge recover`.
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, dict[str, str]],
                 attachments: dict[str, tuple[str, bytes]] | None = None,
                 on_error: Callable[[Exception], None] | None = None) -> None:
        super().__init__(config, on_error, log, "queue full or unencodable")
        self._writer = RecordingWriter(config, metadata, attachments)
        self._queue: collections.deque = collections.deque()  # under the lock: appends and counters
        self._rotate_requested = False
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._closed = False

    # -- public API ----------------------------------------------------------------------------------
    def start(self) -> "ThreadRecorder":
        """Create the first file (errors raise here, in the caller) and start the recorder thread."""
        if self._thread is not None or self._closed:
            raise RecorderError("recorder already started or closed")
        path = self._writer.open()
        self._accepting = True
        self._thread = threading.Thread(target=self._run, name="armbridge-recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", path)
        return self

    def write_raw(self, link: str, direction: str, raw: bytes, t_ns: int, read_id: int | None = None) -> bool:
        """Queue one MAVLink frame as received ("rx") or sent ("tx") on `link` at host time `t_ns`.
        read_id: the link's read id (armbridge.drivers.link taps pass it), recorded as the message's `sequence`;
        None: the per-topic counter. The signature is a link tap's (`tap(link)`)."""
        topic = topics.raw_topic(link, direction)  # ValueError for a direction other than rx/tx
        if type(raw) is not bytes:
            if not isinstance(raw, (bytearray, memoryview)):
                raise TypeError(f"raw must be bytes, not {type(raw).__name__}")
            raw = bytes(raw)  # a bytearray could change under us before the recorder thread reads it
        return self._put((topic, None, raw, t_ns, t_ns, read_id))

    def write(self, topic: str, log_time_ns: int, message: dict, publish_time_ns: int | None = None,
              critical: bool = False) -> bool:
        """Queue one typed-topic message (a JSON-able dict, see armbridge.topics); `topic` must be in
        `topics.SCHEMAS` (ValueError otherwise: a programming error, raised here in the caller).
        critical: the reserved lane (safety transitions): queued even when the queue is full."""
        schema = topics.SCHEMAS.get(topic)
        if schema is None:
            raise ValueError(f"unknown topic {topic!r}: register its schema in armbridge.topics.SCHEMAS")
        return self._put((topic, schema, message, log_time_ns,
                          log_time_ns if publish_time_ns is None else publish_time_ns, None), critical)

    def flush(self, period_ns: int = 0) -> None:
        """Nothing to do: the recorder thread takes items straight from the queue."""

    def rotate(self) -> None:
        """Ask the recorder thread to finish the current file and continue in the next part.
        Thread- and signal-safe (it only sets a flag)."""
        self._rotate_requested = True

    def close(self, timeout: float | None = None) -> None:
        """Stop accepting, drain the queue, finish the file (summary and index). Idempotent."""
        with self._lock:
            self._accepting = False
            self._stopping = True
            self._closed = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            if thread.is_alive():
                log.error("recorder thread still writing after %.1f s", timeout or 0)

    @property
    def started(self) -> bool:
        return self._thread is not None

    @property
    def paths(self) -> list[Path]:
        return list(self._writer.files)

    @property
    def stats(self) -> RecorderStats:
        w = self._writer
        return RecorderStats(
            enqueued=self._enqueued, written=w.written, dropped=self._dropped,
            queue_high_water=self._high_water, bytes_written=w.bytes_written,
            files=list(w.files), current_file=w.current_file,
            error=self._error_text(), rejected=self._rejected)

    # -- caller side ---------------------------------------------------------------------------------
    def _put(self, item: tuple, critical: bool = False) -> bool:
        with self._lock:
            q = self._queue
            if not self._accepting or (len(q) >= self.config.queue_size and not critical):
                self._dropped += 1
                return False
            q.append(item)
            self._enqueued += 1
            if len(q) > self._high_water:
                self._high_water = len(q)
        return True

    # -- recorder thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as err:  # the recorder thread never dies silently
            self._fail(err if isinstance(err, Exception) else RecorderError(repr(err)))

    def _loop(self) -> None:
        q = self._queue
        w = self._writer
        while True:
            n = 0
            while q and n < BATCH:  # small batches, then yield the GIL to the control thread
                self._handle(q.popleft())
                n += 1
            now = time.monotonic()
            if self._rotate_requested:
                self._rotate_requested = False
                w.rotate()
            w.tick(now)
            self._drops.poll(self._dropped, now)
            if self._stopping and not q:
                break
            time.sleep(0.002 if n == 0 else 0)
        if self._dropped != self._drops.logged:
            log.warning("recorder dropped %d items in total", self._dropped)
        w.finish()

    def _handle(self, item: tuple) -> None:
        topic, schema, value, log_time, publish_time, sequence = item
        try:  # a caller's bad value is a counted, logged rejection, never the end of the recording
            self._writer.write(topic, value if schema is None else topics.encode(value), log_time,
                               publish_time, schema, sequence)
        except (TypeError, ValueError, OverflowError) as err:
            with self._lock:
                self._reject_locked(topic, err)

    def _fail(self, err: Exception) -> None:
        with self._lock:
            if not self._failed_locked(err):
                return
            lost = len(self._queue)
            self._queue.clear()
            self._dropped += lost
        log.error("recording stopped: %s (%d queued items lost; later writes are dropped)", err, lost)
        lost = self._writer.abort()
        with self._lock:
            self._dropped += lost  # messages of chunks whose write failed
        self._report(err)
