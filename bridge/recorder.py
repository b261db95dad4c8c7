"""The MCAP recorder: the only part of armbridge that writes MCAP.

A `Recorder` is a listener with its own thread. The control loop calls `write_raw()` / `write()`, which
only append a small tuple to a bounded queue (never touching disk, never encoding JSON); the recorder
thread encodes, builds chunks and writes them. The topic contract is `bridge.topics` / `logs/README.md`.
The daemon uses the process-backed twin, `bridge.recorder_process.ProcessRecorder`, which runs this
writer code (`_drain`, `_periodic`, `_end`) in a child process so none of it shares the control loop's
GIL.

Crash safety: the current chunk is closed, written and flushed to the OS at least every
`chunk_seconds` (0.5 s) and the file is fsync'ed at most ~2/s, so after SIGKILL everything recorded more
than ~1 s earlier is in the file; `armbridge recover` turns such a file (no summary, maybe a torn last
record) into a valid indexed one. Every write to the file is a transaction: if it fails (ENOSPC), the
file is truncated back to the end of the last complete record, so what was written stays readable.

The file format is written here with the reference `mcap.records` classes rather than
`mcap.writer.Writer`, because the recorder needs what Writer does not give: writes whose failure leaves
the file at a record boundary, and a summary that describes only what reached the disk.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime as _dt
import errno
import logging
import os
import struct
import threading
import time
import zlib
from pathlib import Path
from typing import Callable

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from bridge import __version__, topics

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover - zstandard is a dependency of mcap in practice
    _zstd = None

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
LIBRARY = f"armbridge {__version__}"
PROFILE = ""
MiB = 1024 * 1024
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log/publish time

#: All writes to recording files, and free-space checks, go through these; tests replace them to inject
#: ENOSPC or a nearly full disk.
_write_fd = os.write
_statvfs = os.statvfs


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


def check_out_dir(path: str | os.PathLike, min_free_bytes: int = 0) -> Path:
    """Make sure `path` can hold recordings before anything starts: create it (and its parents) if
    missing, then prove it is a writable directory by creating and removing a probe file, and that it
    has `min_free_bytes` free. Returns the path; raises OutDirError with a specific reason otherwise.
    Everything that records calls this first (run, demo, replay's what-if, both recorders' start)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutDirError(p, "not a directory", "it is a file" if p.is_file() else "it exists and is not one")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as err:
        blocker = next((q for q in [p, *p.parents] if q.exists() and not q.is_dir()), None)
        raise OutDirError(p, "not a directory", f"{blocker} is a file" if blocker and blocker != p
                          else err.strerror or str(err)) from err
    except OSError as err:
        if err.errno == errno.EROFS:
            raise OutDirError(p, "read-only filesystem", "cannot create it") from err
        raise OutDirError(p, "cannot create", err.strerror or str(err)) from err
    try:
        st = _statvfs(p)
    except OSError as err:
        raise OutDirError(p, "not writable", f"cannot check its filesystem: {err.strerror or err}") from err
    if getattr(st, "f_flag", 0) & getattr(os, "ST_RDONLY", 1):
        raise OutDirError(p, "read-only filesystem")
    probe = p / f".armbridge-probe-{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600))
        os.unlink(probe)
    except OSError as err:
        if err.errno == errno.EROFS:
            raise OutDirError(p, "read-only filesystem") from err
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise OutDirError(p, "too little free space", err.strerror) from err
        raise OutDirError(p, "not writable", f"cannot create a file in it: {err.strerror or err}") from err
    free = st.f_bavail * st.f_frsize
    if free < min_free_bytes:
        raise OutDirError(p, "too little free space", f"{free} bytes free, below min_free_bytes {min_free_bytes}")
    return p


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


def part_path(out_dir: Path, prefix: str, part: int) -> Path:
    """File name of rotated part `part`: `<prefix>.mcap`, then `<prefix>-001.mcap`, `-002`, ..."""
    return Path(out_dir) / (f"{prefix}.mcap" if part == 0 else f"{prefix}-{part:03d}.mcap")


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
    # CPU policy of the recorder process (bridge.recorder_process only): "idle" (SCHED_IDLE: runs only
    # on otherwise idle CPU, never delays the control loop; under sustained full load it falls behind,
    # then drops, counted), "batch" (SCHED_BATCH at nice 10: a guaranteed share), "normal" (inherited)
    process_priority: str = "idle"

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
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
    """A snapshot of the recorder's counters. `written` counts messages that reached the file."""

    enqueued: int
    written: int
    dropped: int  # queue full, recorder closed/failed or not started: never silent
    queue_high_water: int
    bytes_written: int
    files: list[Path]
    current_file: Path | None
    error: str | None
    rejected: int = 0  # messages that could not be encoded as JSON (a caller bug), logged


class _McapFile:
    """One MCAP file written record by record; each write either fully lands or is truncated away.

    Schemas and channels go into the chunk that first uses them, as mcap's Writer does, so a stream
    reader finds them before their messages even in a file that has no summary.
    """

    def __init__(self, path: Path, chunk_compression: str = "zstd") -> None:
        self.path = path
        # O_EXCL: never overwrite a recording.
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
        self.offset = 0  # end of the last complete write
        self.closed = False
        self.lost_messages = 0  # messages of chunks whose write failed
        self._compressor = _zstd.ZstdCompressor(level=3) if (chunk_compression == "zstd" and _zstd) else None
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0,
                                 channel_message_counts=collections.defaultdict(int), chunk_count=0,
                                 message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)
        self._new_chunk()

    # -- chunk being built ---------------------------------------------------------------------------
    def _new_chunk(self) -> None:
        self._chunk = RecordBuilder()
        self._chunk_index: dict[int, list[tuple[int, int]]] = {}
        self.chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self.chunk_opened = 0.0  # monotonic time of the first message in the chunk

    @property
    def chunk_size(self) -> int:
        return self._chunk.count

    @property
    def has_messages(self) -> bool:
        return self._stats.message_count + self.chunk_messages > 0

    @property
    def size(self) -> int:
        """Bytes on disk plus the open chunk (uncompressed), for size rotation."""
        return self.offset + self._chunk.count

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        schema.write(self._chunk)
        return schema_id

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None) -> int:
        channel_id = len(self._channels) + 1
        channel = Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel_id] = channel
        channel.write(self._chunk)
        return channel_id

    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int) -> None:
        if self.chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
            self.chunk_opened = time.monotonic()
        else:
            self._chunk_start = min(self._chunk_start, log_time)
            self._chunk_end = max(self._chunk_end, log_time)
        chunk = self._chunk
        self._chunk_index.setdefault(channel_id, []).append((log_time, chunk.count))
        # the bytes mcap.records.Message.write makes, in one pack instead of seven writes and two seeks
        chunk.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF,
                                       log_time, publish_time))
        chunk.write(data)
        self.chunk_messages += 1

    # -- writes to disk ------------------------------------------------------------------------------
    def _commit(self, data: bytes) -> None:
        """Write `data` completely or truncate the file back to where it was and raise."""
        view = memoryview(data)
        written = 0
        try:
            while written < len(view):
                n = _write_fd(self._fd, view[written:])
                if n <= 0:
                    raise OSError(errno.EIO, "write returned 0")
                written += n
        except OSError:
            try:
                # Truncating does not move the file position: seek back too, or the next write would
                # leave a hole of zeros where the torn record was.
                os.ftruncate(self._fd, self.offset)
                os.lseek(self._fd, self.offset, os.SEEK_SET)
            except OSError as trunc_err:  # the file may now end in a torn record; recover handles it
                log.error("cannot truncate %s back to %d after a failed write: %s", self.path, self.offset, trunc_err)
            raise
        self.offset += len(view)

    def start(self) -> None:
        b = RecordBuilder()
        b.write(MCAP_MAGIC)
        Header(profile=PROFILE, library=LIBRARY).write(b)
        self._commit(b.end())

    def flush_chunk(self) -> int:
        """Close the open chunk and write it with its message indexes; returns messages written."""
        n = self.chunk_messages
        if n == 0:
            return 0
        raw = self._chunk.end()
        if self._compressor is not None:
            compression, payload = "zstd", self._compressor.compress(raw)
        else:
            compression, payload = "", raw
        chunk = Chunk(compression=compression, data=payload, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(raw),
                      uncompressed_size=len(raw))
        b = RecordBuilder()
        chunk.write(b)
        chunk_length = b.count
        offsets: dict[int, int] = {}
        for channel_id, records in self._chunk_index.items():
            offsets[channel_id] = self.offset + b.count
            MessageIndex(channel_id=channel_id, records=records).write(b)
        index = ChunkIndex(message_start_time=self._chunk_start, message_end_time=self._chunk_end,
                           chunk_start_offset=self.offset, chunk_length=chunk_length,
                           message_index_offsets=offsets, message_index_length=b.count - chunk_length,
                           compression=compression, compressed_size=len(payload), uncompressed_size=len(raw))
        counts = {cid: len(r) for cid, r in self._chunk_index.items()}
        start, end = self._chunk_start, self._chunk_end
        self._new_chunk()  # on failure the chunk is lost either way; the file stays consistent
        try:
            self._commit(b.end())
        except OSError:
            self.lost_messages += n
            raise
        # Only what reached the disk enters the summary.
        self._chunk_indexes.append(index)
        st = self._stats
        st.message_start_time = start if st.message_count == 0 else min(start, st.message_start_time)
        st.message_end_time = max(end, st.message_end_time)
        st.message_count += n
        st.chunk_count += 1
        for cid, c in counts.items():
            st.channel_message_counts[cid] += c
        return n

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.flush_chunk()
        b = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(b)
        index = MetadataIndex(offset=self.offset, length=b.count, name=name)
        self._commit(b.end())
        self._metadata_indexes.append(index)
        self._stats.metadata_count += 1

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int) -> None:
        self.flush_chunk()
        b = RecordBuilder()
        Attachment(create_time=log_time, log_time=log_time, name=name, media_type=media_type,
                   data=bytes(data)).write(b)
        index = AttachmentIndex(offset=self.offset, length=b.count, log_time=log_time, create_time=log_time,
                                data_size=len(data), name=name, media_type=media_type)
        self._commit(b.end())
        self._attachment_indexes.append(index)
        self._stats.attachment_count += 1

    def sync(self) -> None:
        os.fsync(self._fd)

    def finish(self) -> None:
        """Close the chunk, write DataEnd, the summary (repeated schemas and channels, statistics, all
        indexes, summary offsets) and the footer, fsync and close. Idempotent."""
        if self.closed:
            return
        try:
            self.flush_chunk()
            b = RecordBuilder()
            DataEnd(data_section_crc=0).write(b)
            summary_start = self.offset + b.count
            s = RecordBuilder()
            groups: list[SummaryOffset] = []

            def group(opcode: int, records: list) -> None:
                if not records:
                    return
                start = s.count
                for r in records:
                    r.write(s)
                groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                            group_length=s.count - start))

            st = self._stats
            st.schema_count = len(self._schemas)
            st.channel_count = len(self._channels)
            group(Opcode.SCHEMA, list(self._schemas.values()))
            group(Opcode.CHANNEL, list(self._channels.values()))
            group(Opcode.STATISTICS, [st])
            group(Opcode.CHUNK_INDEX, self._chunk_indexes)
            group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
            group(Opcode.METADATA_INDEX, self._metadata_indexes)
            summary_offset_start = summary_start + s.count
            for g in groups:
                g.write(s)
            summary = s.end()
            crc = zlib.crc32(summary)
            crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
            b.write(summary)
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                   summary_crc=crc).write(b)
            b.write(MCAP_MAGIC)
            self._commit(b.end())
            self.sync()
        finally:
            self.close()

    def close(self) -> None:
        """Close without finishing (the file is then recoverable, not indexed)."""
        if not self.closed:
            self.closed = True
            try:
                os.close(self._fd)
            except OSError as err:
                log.error("closing %s: %s", self.path, err)


class Recorder:
    """Records raw MAVLink frames and typed topics to MCAP on its own thread.

    `write_raw()` and `write()` are cheap and never block on disk: they append a small tuple to a
    bounded queue and return False when the item was dropped (queue full, not started, closed, or the
    recording failed); every drop is counted in `stats.dropped` and logged (rate-limited). A message dict
    passed to `write()` belongs to the recorder from then on: the caller must not mutate it.

    A failure (disk full, free space below `min_free_bytes`, any I/O error) stops the recording: the
    error is logged at ERROR, kept in `error`, `on_error(err)` is called once (on the recorder thread),
    the current file is finished if possible and otherwise left recoverable by `armbridge recover`.
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, dict[str, str]],
                 attachments: dict[str, tuple[str, bytes]] | None = None,
                 on_error: Callable[[Exception], None] | None = None) -> None:
        self.config = config
        self._metadata, self._attachments = check_metadata(metadata, attachments)
        self._on_error = on_error
        self._prefix = config.prefix or default_prefix()
        self._started_utc = ""

        self._lock = threading.Lock()  # guards the producer side: queue append + counters
        self._queue: collections.deque = collections.deque()
        self._accepting = False
        self._enqueued = 0
        self._dropped = 0
        self._high_water = 0

        self._written = 0
        self._rejected = 0
        self._bytes_done = 0  # bytes of finished files
        self._files: list[Path] = []
        self._file: _McapFile | None = None
        self._part = 0
        self._file_opened = 0.0
        self._channels: dict[str, int] = {}  # topic -> channel id in the current file
        self._sequence: dict[str, int] = collections.defaultdict(int)  # per topic, across parts
        self._rotate_requested = False
        self._stopping = False
        self._error: Exception | None = None
        self._thread: threading.Thread | None = None
        self._closed = False
        self._last_sync = 0.0
        self._dirty = False
        self._last_space = self._last_drop_log = 0.0
        self._dropped_logged = 0

    # -- public API ----------------------------------------------------------------------------------
    def start(self) -> "Recorder":
        """Create the first file (errors raise here, in the caller) and start the recorder thread."""
        if self._thread is not None or self._closed:
            raise RecorderError("recorder already started or closed")
        self._begin()
        self._thread = threading.Thread(target=self._run, name="armbridge-recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", self._file.path if self._file else None)
        return self

    def _begin(self) -> None:
        """Create the log folder and the first file and start accepting; errors raise RecorderError."""
        cfg = self.config
        check_out_dir(cfg.out_dir)  # again here: the folder may have gone since the caller checked it
        self._started_utc = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        self._check_space()
        self._rotate_requested = False
        self._open_part()
        self._accepting = True

    def write_raw(self, link: str, direction: str, raw: bytes, t_ns: int, read_id: int | None = None) -> bool:
        """Queue one MAVLink frame as received ("rx") or sent ("tx") on `link` at host time `t_ns`.
        read_id: the link's read id (drivers.link taps pass it), recorded as the message's `sequence`;
        None: the per-topic counter. The signature is a link tap's, so
        `link.add_tap(functools.partial(recorder.write_raw, name))` records every frame of a link."""
        if direction != "rx" and direction != "tx":
            raise ValueError(f"direction must be 'rx' or 'tx', not {direction!r}")
        if type(raw) is not bytes:
            if not isinstance(raw, (bytearray, memoryview)):
                raise TypeError(f"raw must be bytes, not {type(raw).__name__}")
            raw = bytes(raw)  # a bytearray could change under us before the recorder thread reads it
        return self._put(("r", link, direction, raw, t_ns, read_id))

    def write(self, topic: str, log_time_ns: int, message: dict, publish_time_ns: int | None = None,
              critical: bool = False) -> bool:
        """Queue one typed-topic message (a JSON-able dict, see bridge.topics); `topic` must be in
        `topics.SCHEMAS` (ValueError otherwise: a programming error, raised here in the caller).
        critical: the reserved lane (safety transitions): queued even when the queue is full."""
        if topic not in topics.SCHEMAS:
            raise ValueError(f"unknown topic {topic!r}: register its schema in bridge.topics.SCHEMAS")
        return self._put(("j", topic, message, log_time_ns,
                          log_time_ns if publish_time_ns is None else publish_time_ns), critical)

    def flush(self, period_ns: int = 0) -> None:
        """Nothing to do here: the recorder thread takes items straight from the queue. (The
        process-backed twin, `bridge.recorder_process.ProcessRecorder`, hands its buffer over here.)"""

    def rotate(self) -> None:
        """Ask the recorder thread to finish the current file and continue in the next part.
        Thread- and signal-safe (it only sets a flag)."""
        self._rotate_requested = True

    def close(self, timeout: float | None = None) -> None:
        """Stop accepting, drain the queue, finish the file (summary and index). Idempotent."""
        with self._lock:
            self._accepting = False
            self._stopping = True
            already = self._closed
            self._closed = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
            if thread.is_alive():
                log.error("recorder thread still writing after %.1f s", timeout or 0)
        elif thread is None and not already and self._file is not None:
            self._finish_file()

    def __enter__(self) -> "Recorder":
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def error(self) -> Exception | None:
        """The error that stopped the recording, or None."""
        return self._error

    @property
    def paths(self) -> list[Path]:
        """Files created so far, in order (the last one may still be open)."""
        return list(self._files)

    @property
    def stats(self) -> RecorderStats:
        f = self._file
        current = f.path if f is not None and not f.closed else None
        return RecorderStats(
            enqueued=self._enqueued, written=self._written, dropped=self._dropped,
            queue_high_water=self._high_water,
            bytes_written=self._bytes_done + (f.offset if f is not None and not f.closed else 0),
            files=list(self._files), current_file=current,
            error=None if self._error is None else f"{type(self._error).__name__}: {self._error}",
            rejected=self._rejected)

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
        self._last_space = self._last_drop_log = time.monotonic()
        self._dropped_logged = 0
        while True:
            n = self._drain(256)  # small batches, then yield the GIL to the control thread
            self._periodic(time.monotonic())
            if self._stopping and not q:
                break
            time.sleep(0.002 if n == 0 else 0)
        self._end()

    def _drain(self, limit: int) -> int:
        """Write up to `limit` queued items into the open chunk (closing chunks that grow too big)."""
        cfg = self.config
        q = self._queue
        n = 0
        while q and n < limit:
            self._handle(q.popleft())
            n += 1
            if self._file.chunk_size >= cfg.chunk_bytes:
                self._flush_chunk()
                if cfg.rotate_bytes is not None and self._file.offset >= cfg.rotate_bytes:
                    self._rotate_now()
        return n

    def _periodic(self, now: float) -> None:
        """Age-based chunk flush, fsync, rotation, free-space check and drop logging."""
        cfg = self.config
        f = self._file
        if f.chunk_messages and (now - f.chunk_opened >= cfg.chunk_seconds or f.chunk_size >= cfg.chunk_bytes):
            self._flush_chunk()
        if self._dirty and now - self._last_sync >= 0.5:
            self._sync()
        # Size rotation needs a message in the part, or metadata larger than rotate_bytes would
        # make empty parts forever.
        if self._rotate_requested or (cfg.rotate_bytes is not None and f.size >= cfg.rotate_bytes
                                      and f.has_messages) or (
                cfg.rotate_seconds is not None and now - self._file_opened >= cfg.rotate_seconds):
            self._rotate_requested = False
            self._rotate_now()
        if now - self._last_space >= 1.0:
            self._last_space = now
            self._check_space()
        if self._dropped != self._dropped_logged and now - self._last_drop_log >= 1.0:
            log.warning("recorder dropped %d items in the last %.1f s (queue full or unencodable; "
                        "%d dropped in total)",
                        self._dropped - self._dropped_logged, now - self._last_drop_log, self._dropped)
            self._dropped_logged, self._last_drop_log = self._dropped, now

    def _end(self) -> None:
        """Log the drop total and finish the file (the queue is drained)."""
        if self._dropped != self._dropped_logged:
            log.warning("recorder dropped %d items in total", self._dropped)
        self._finish_file()

    def _handle(self, item: tuple) -> None:
        f = self._file
        try:  # a caller's bad value is a counted, logged rejection, never the end of the recording
            if item[0] == "r":
                _, link, direction, data, t_ns, seq = item
                topic = (topics.MAVLINK_RX_PREFIX if direction == "rx" else topics.MAVLINK_TX_PREFIX) + str(link)
                log_time = publish_time = _time_ns(t_ns)
                schema = None
            elif item[0] == "p":  # pre-encoded (the process recorder): JSON bytes or a raw frame
                _, topic, data, log_time, publish_time, schema, seq = item
            else:
                seq = None
                _, topic, message, log_time, publish_time = item
                log_time, publish_time = _time_ns(log_time), _time_ns(publish_time)
                data = topics.encode(message)
                schema = topics.SCHEMAS[topic]
            if seq is not None:
                seq = int(seq) & 0xFFFFFFFF  # MCAP's u32: a read id wraps after 2**32 reads
        except (TypeError, ValueError, OverflowError) as err:
            self._rejected += 1
            with self._lock:
                self._dropped += 1  # unrecorded is unrecorded, whatever the reason
            if self._rejected <= 10 or self._rejected % 1000 == 0:
                log.error("cannot record a %s message (%d rejected so far): %s", item[1], self._rejected, err)
            return
        cid = self._channels.get(topic)
        if cid is None:
            if schema is None:  # a raw channel: its sequence is the read id when its first frame has one
                cid = f.add_channel(topic, topics.MAVLINK_ENCODING, 0,
                                    topics.RAW_READ_ID_METADATA if seq is not None else None)
            else:
                sid = f.add_schema(schema.name, schema.encoding, schema.data)
                cid = f.add_channel(topic, schema.message_encoding, sid)
            self._channels[topic] = cid
        if seq is None:
            seq = self._sequence[topic]
            self._sequence[topic] = seq + 1
        f.add_message(cid, log_time, publish_time, data, seq)

    def _flush_chunk(self) -> None:
        try:
            self._written += self._file.flush_chunk()
        except OSError as err:
            raise _disk_error(err, self._file.path) from err
        self._dirty = True

    def _sync(self) -> None:
        try:
            self._file.sync()
        except OSError as err:
            raise _disk_error(err, self._file.path) from err
        self._dirty = False
        self._last_sync = time.monotonic()

    def _check_space(self) -> None:
        try:
            st = _statvfs(self.config.out_dir)
        except OSError as err:
            raise RecorderError(f"cannot check free space of {self.config.out_dir}: {err}") from err
        free = st.f_bavail * st.f_frsize
        if free < self.config.min_free_bytes:
            raise DiskFullError(f"free space on {self.config.out_dir} is {free} bytes, below min_free_bytes "
                                f"{self.config.min_free_bytes}: recording stopped")

    def _open_part(self) -> None:
        path = part_path(self.config.out_dir, self._prefix, self._part)
        try:
            f = _McapFile(path)
        except FileExistsError as err:
            raise RecorderError(f"{path} exists; choose another prefix") from err
        except OSError as err:
            raise RecorderError(f"cannot create {path}: {err}") from err
        self._files.append(path)
        self._file = f
        self._file_opened = time.monotonic()
        self._channels = {}
        now_ns = time.time_ns()
        try:
            f.start()
            for name, record in self._metadata.items():
                f.add_metadata(name, record)
            f.add_metadata("recording", {
                "part": str(self._part), "prefix": self._prefix, "started_utc": self._started_utc,
                "previous_file": self._files[-2].name if len(self._files) > 1 else "",
            })
            for name, (media_type, data) in self._attachments.items():
                f.add_attachment(name, media_type, data, now_ns)
        except OSError as err:
            f.close()
            raise _disk_error(err, path) from err

    def _finish_file(self) -> None:
        f = self._file
        if f is None or f.closed:
            return
        messages = f.chunk_messages
        try:
            f.finish()
        except OSError as err:
            raise _disk_error(err, f.path) from err
        self._written += messages
        self._bytes_done += f.offset
        self._dirty = False
        log.info("finished %s (%d bytes)", f.path, f.offset)

    def _rotate_now(self) -> None:
        self._finish_file()
        self._part += 1
        self._open_part()
        log.info("rotated to %s", self._file.path)

    def _fail(self, err: Exception) -> None:
        with self._lock:
            if self._error is not None:
                return
            self._error = err
            self._accepting = False
            lost = len(self._queue)
            self._queue.clear()
            self._dropped += lost
        log.error("recording stopped: %s (%d queued items lost; later writes are dropped)", err, lost)
        f = self._file
        if f is not None:
            pending = f.chunk_messages
            if not f.closed:
                try:
                    f.finish()
                    self._written += pending
                    log.error("%s finished and valid up to the failure", f.path)
                except Exception as finish_err:
                    f.close()
                    log.error("%s could not be finished (%s); run 'armbridge recover %s'",
                              f.path, finish_err, f.path)
                self._bytes_done += f.offset
            with self._lock:
                # Messages of chunks whose write failed (the one that failed, and maybe the last one).
                self._dropped += f.lost_messages
        if self._on_error is not None:
            try:
                self._on_error(err)
            except Exception:
                log.exception("recorder on_error callback raised")


def _time_ns(t) -> int:
    """An MCAP timestamp: integer ns in [0, 2**64)."""
    t = int(t)
    if not 0 <= t < 2**64:
        raise ValueError(f"timestamp {t} ns outside [0, 2**64)")
    return t


def _disk_error(err: OSError, path: Path) -> RecorderError:
    if err.errno == errno.ENOSPC or err.errno == errno.EDQUOT:
        return DiskFullError(f"disk full writing {path}: {err}")
    return RecorderError(f"cannot write {path}: {err}")
