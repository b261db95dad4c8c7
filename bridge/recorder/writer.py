"""The MCAP writer core: the only code in armbridge that writes MCAP.

Two layers, both single-threaded (the sink's writer thread, or the recorder process, calls them):

- `McapFile`: one MCAP file written record by record. Every write to disk is a transaction: if it fails
  (ENOSPC), the file is truncated back to the end of the last complete record, so what was written stays
  readable; the summary describes only what reached the disk. Schemas and channels go into the chunk
  that first uses them, as mcap's Writer does, so a stream reader finds them before their messages even
  in a file that has no summary. `armbridge recover` writes its output with it too.
- `RecordingWriter`: a recording, the parts `<prefix>.mcap`, `<prefix>-001.mcap`, ... each a complete
  file with the metadata, a `recording` record and the attachments; one channel per topic; and the
  policy of `RecorderConfig`: a chunk closed at `chunk_bytes` or after `chunk_seconds`, fsync at most
  ~2/s, rotation by size, age or request, a free-space check about once a second.

Crash safety: the current chunk is closed, written and flushed to the OS at least every `chunk_seconds`
(0.5 s) and the file is fsync'ed at most ~2/s, so after SIGKILL everything recorded more than ~1 s
earlier is in the file; `armbridge recover` turns such a file (no summary, maybe a torn last record) into
a valid indexed one.

The records are the reference `mcap.records` classes and `mcap.data_stream.RecordBuilder`, the magic
and opcodes `mcap`'s; not `mcap.writer.Writer`, because it gives neither writes whose failure leaves the
file at a record boundary nor a summary of only what reached the disk (its counters move before the
write). The one layout packed by hand, for speed, is the message record's head (`MESSAGE_HEAD`), which
the scanner reads too; tests/test_recorder.py checks it against `mcap.records.Message`.
"""

from __future__ import annotations

import collections
import datetime as _dt
import errno
import logging
import os
import struct
import time
import zlib
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.writer import MCAP0_MAGIC as MAGIC

from armbridge import __version__, topics
from armbridge.recorder.sink import DiskFullError, OutDirError, RecorderConfig, RecorderError, check_metadata, \
    default_prefix

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover - zstandard is a dependency of mcap in practice
    _zstd = None

log = logging.getLogger(__name__)

LIBRARY = f"armbridge {__version__}"
PROFILE = ""
#: A message record up to its data: opcode, record length, channel id, sequence, log time, publish time
#: (the fields of mcap.records.Message, in its order).
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = MESSAGE_HEAD.size - 9  # the record length counts the fields after opcode and length
#: How often, at most, a recording is fsync'ed (s), and its free space checked (s).
SYNC_PERIOD_S = 0.5
SPACE_PERIOD_S = 1.0

#: All writes to recording files, and free-space checks, go through these; tests replace them to inject
#: ENOSPC or a nearly full disk.
write_fd = os.write
statvfs = os.statvfs


def check_out_dir(path: str | os.PathLike, min_free_bytes: int = 0) -> Path:
    """Make sure `path` can hold recordings before anything starts: create it (and its parents) if
    missing, then prove it is a writable directory by creating and removing a probe file, and that it
    has `min_free_bytes` free. Returns the path; raises OutDirError with a specific reason otherwise.
    Everything that records calls this first (run, demo, replay's what-if, both sinks' start)."""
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
        st = statvfs(p)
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


def part_path(out_dir: Path, prefix: str, part: int) -> Path:
    """File name of rotated part `part`: `<prefix>.mcap`, then `<prefix>-001.mcap`, `-002`, ..."""
    return Path(out_dir) / (f"{prefix}.mcap" if part == 0 else f"{prefix}-{part:03d}.mcap")


def mcap_timestamp(t) -> int:
    """An MCAP timestamp: integer ns in [0, 2**64) (ValueError / TypeError otherwise)."""
    t = int(t)
    if not 0 <= t < 2**64:
        raise ValueError(f"timestamp {t} ns outside [0, 2**64)")
    return t


def disk_error(err: OSError, path: Path) -> RecorderError:
    """The RecorderError for a failed write to `path`: DiskFullError when the disk is full."""
    if err.errno == errno.ENOSPC or err.errno == errno.EDQUOT:
        return DiskFullError(f"disk full writing {path}: {err}")
    return RecorderError(f"cannot write {path}: {err}")


class McapFile:
    """One MCAP file written record by record; each write either fully lands or is truncated away.
    Created exclusively (an existing file is never overwritten: FileExistsError). Raises OSError."""

    def __init__(self, path: Path, chunk_compression: str = "zstd") -> None:
        self.path = Path(path)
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
        """Uncompressed bytes in the open chunk."""
        return self._chunk.count

    @property
    def has_messages(self) -> bool:
        return self._stats.message_count + self.chunk_messages > 0

    @property
    def message_count(self) -> int:
        """Messages written to disk (in closed chunks)."""
        return self._stats.message_count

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
        """Append a message to the open chunk (times: u64 ns, sequence: u32; struct.error otherwise)."""
        head = MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence,
                                 log_time, publish_time)  # packed first: a bad field changes nothing
        if self.chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
            self.chunk_opened = time.monotonic()
        else:
            self._chunk_start = min(self._chunk_start, log_time)
            self._chunk_end = max(self._chunk_end, log_time)
        chunk = self._chunk
        self._chunk_index.setdefault(channel_id, []).append((log_time, chunk.count))
        # the bytes mcap.records.Message.write makes, in one pack instead of seven writes and two seeks
        chunk.write(head)
        chunk.write(data)
        self.chunk_messages += 1

    # -- writes to disk ------------------------------------------------------------------------------
    def _commit(self, data: bytes) -> None:
        """Write `data` completely or truncate the file back to where it was and raise."""
        view = memoryview(data)
        written = 0
        try:
            while written < len(view):
                n = write_fd(self._fd, view[written:])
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

    def start(self, profile: str = PROFILE, library: str = LIBRARY) -> None:
        """The magic and the header record."""
        b = RecordBuilder()
        b.write(MAGIC)
        Header(profile=profile, library=library).write(b)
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

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int,
                       create_time: int | None = None) -> None:
        create_time = log_time if create_time is None else create_time
        self.flush_chunk()
        b = RecordBuilder()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=bytes(data)).write(b)
        index = AttachmentIndex(offset=self.offset, length=b.count, log_time=log_time, create_time=create_time,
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
            b.write(MAGIC)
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


class RecordingWriter:
    """A recording on disk, part after part, under the policy of a RecorderConfig.

    `open()` creates the first part; `write()` adds a message (encoded bytes) to its topic's channel;
    `tick()`, called at least every few ms, closes old chunks, fsyncs, rotates and checks the free space;
    `rotate()` starts the next part now; `finish()` ends the recording. Any failure to write raises
    RecorderError (DiskFullError when the disk is full or free space below `min_free_bytes`); the caller
    then calls `abort()`, which keeps what can be kept. Single-threaded; the counters (`written`,
    `bytes_written`, `files`, `current_file`) may be read from other threads.
    """

    def __init__(self, config: RecorderConfig, metadata: dict[str, dict[str, str]],
                 attachments: dict[str, tuple[str, bytes]] | None = None) -> None:
        self.config = config
        self.metadata, self.attachments = check_metadata(metadata, attachments)
        self.prefix = config.prefix or default_prefix()
        self.files: list[Path] = []
        self.written = 0  # messages that reached a file
        self._file: McapFile | None = None
        self._bytes_done = 0  # bytes of finished files
        self._part = 0
        self._started_utc = ""
        self._opened = 0.0  # monotonic time the current part was opened
        self._channels: dict[str, int] = {}  # topic -> channel id in the current part
        self._sequence: dict[str, int] = collections.defaultdict(int)  # per topic, across parts
        self._dirty = False
        self._last_sync = self._last_space = 0.0

    @property
    def current_file(self) -> Path | None:
        f = self._file
        return f.path if f is not None and not f.closed else None

    @property
    def bytes_written(self) -> int:
        f = self._file
        return self._bytes_done + (f.offset if f is not None and not f.closed else 0)

    def open(self) -> Path:
        """Check the folder (again: it may have gone since the caller checked it) and the free space, and
        create the first part; returns its path. Raises RecorderError / OutDirError / DiskFullError."""
        check_out_dir(self.config.out_dir)
        self._started_utc = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        self._check_space()
        self._last_space = time.monotonic()
        self._open_part()
        return self._file.path

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int, schema=None,
              sequence: int | None = None) -> None:
        """Add one message on `topic`: `schema` a armbridge.topics schema (a typed topic, JSON `data`), or
        None for raw MAVLink; sequence: the MCAP sequence (a raw frame's read id, taken mod 2**32), None
        for the per-topic counter. A bad time or sequence raises ValueError / TypeError and changes
        nothing; a failed write raises RecorderError."""
        log_time, publish_time = mcap_timestamp(log_time), mcap_timestamp(publish_time)
        if sequence is not None:
            sequence = int(sequence) & 0xFFFFFFFF  # MCAP's u32: a read id wraps after 2**32 reads
        f = self._file
        cid = self._channels.get(topic)
        if cid is None:
            if schema is None:  # a raw channel: its sequence is the read id when its first frame has one
                cid = f.add_channel(topic, topics.MAVLINK_ENCODING, 0,
                                    topics.RAW_READ_ID_METADATA if sequence is not None else None)
            else:
                cid = f.add_channel(topic, schema.message_encoding,
                                    f.add_schema(schema.name, schema.encoding, schema.data))
            self._channels[topic] = cid
        if sequence is None:
            sequence = self._sequence[topic]
            self._sequence[topic] = (sequence + 1) & 0xFFFFFFFF
        f.add_message(cid, log_time, publish_time, data, sequence)
        cfg = self.config
        if f.chunk_size >= cfg.chunk_bytes:
            self._flush_chunk()
            if cfg.rotate_bytes is not None and f.offset >= cfg.rotate_bytes:
                self.rotate()

    def tick(self, now: float | None = None) -> None:
        """Age-based chunk flush, fsync, rotation by size or age, free-space check (`now`: monotonic s)."""
        now = time.monotonic() if now is None else now
        cfg = self.config
        f = self._file
        if f.chunk_messages and (now - f.chunk_opened >= cfg.chunk_seconds or f.chunk_size >= cfg.chunk_bytes):
            self._flush_chunk()
        if self._dirty and now - self._last_sync >= SYNC_PERIOD_S:
            self._sync(now)
        # Size rotation needs a message in the part, or metadata larger than rotate_bytes would
        # make empty parts forever.
        if (cfg.rotate_bytes is not None and f.size >= cfg.rotate_bytes and f.has_messages) or (
                cfg.rotate_seconds is not None and now - self._opened >= cfg.rotate_seconds):
            self.rotate()
        if now - self._last_space >= SPACE_PERIOD_S:
            self._last_space = now
            self._check_space()

    def rotate(self) -> None:
        """Finish the current part and open the next one."""
        self.finish()
        self._part += 1
        self._open_part()
        log.info("rotated to %s", self._file.path)

    def finish(self) -> None:
        """Finish the current part (summary, index, fsync). Idempotent."""
        f = self._file
        if f is None or f.closed:
            return
        messages = f.chunk_messages
        try:
            f.finish()
        except OSError as err:
            raise disk_error(err, f.path) from err
        self.written += messages
        self._bytes_done += f.offset
        self._dirty = False
        log.info("finished %s (%d bytes)", f.path, f.offset)

    def abort(self) -> int:
        """After a failure: finish the current part if the disk lets us, else leave it recoverable;
        returns the messages lost with chunks whose write failed. Never raises."""
        f = self._file
        if f is None:
            return 0
        if not f.closed:
            pending = f.chunk_messages
            try:
                f.finish()
                self.written += pending
                log.error("%s finished and valid up to the failure", f.path)
            except Exception as err:
                f.close()
                log.error("%s could not be finished (%s); run 'armbridge recover %s'", f.path, err, f.path)
            self._bytes_done += f.offset
        return f.lost_messages

    # -- inside ----------------------------------------------------------------------------------------
    def _flush_chunk(self) -> None:
        try:
            self.written += self._file.flush_chunk()
        except OSError as err:
            raise disk_error(err, self._file.path) from err
        self._dirty = True

    def _sync(self, now: float) -> None:
        try:
            self._file.sync()
        except OSError as err:
            raise disk_error(err, self._file.path) from err
        self._dirty = False
        self._last_sync = now

    def _check_space(self) -> None:
        out = self.config.out_dir
        try:
            st = statvfs(out)
        except OSError as err:
            raise RecorderError(f"cannot check free space of {out}: {err}") from err
        free = st.f_bavail * st.f_frsize
        if free < self.config.min_free_bytes:
            raise DiskFullError(f"free space on {out} is {free} bytes, below min_free_bytes "
                                f"{self.config.min_free_bytes}: recording stopped")

    def _open_part(self) -> None:
        path = part_path(self.config.out_dir, self.prefix, self._part)
        try:
            f = McapFile(path)
        except FileExistsError as err:
            raise RecorderError(f"{path} exists; choose another prefix") from err
        except OSError as err:
            raise RecorderError(f"cannot create {path}: {err}") from err
        self.files.append(path)
        self._file = f
        self._opened = time.monotonic()
        self._channels = {}
        now_ns = time.time_ns()
        try:
            f.start()
            for name, record in self.metadata.items():
                f.add_metadata(name, record)
            f.add_metadata("recording", {
                "part": str(self._part), "prefix": self.prefix, "started_utc": self._started_utc,
                "previous_file": self.files[-2].name if len(self.files) > 1 else "",
            })
            for name, (media_type, data) in self.attachments.items():
                f.add_attachment(name, media_type, data, now_ns)
        except OSError as err:
            f.close()
            raise disk_error(err, path) from err
