"""Read what survives of a damaged recording, and rebuild it as a valid, indexed MCAP.

A recording cut short (SIGKILL, power loss, disk full) has no summary or footer and may end in a torn
record. `TolerantReader` walks the file record by record from the start, as a stream reader does,
parsing each complete record with the reference `mcap` parser, and stops cleanly at the first record
that is torn or corrupt. `recover()` copies every complete record up to that point (schemas, channels,
messages from complete chunks, metadata, attachments) into a new file written by the reference
`mcap.writer.Writer`, which adds chunk and message indexes, statistics and the summary.

    armbridge recover FILE [-o OUT | --in-place] [--force]
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import logging
import os
import struct
import sys
from pathlib import Path
from typing import Iterator

from mcap.opcode import Opcode
from mcap.reader import breakup_chunk
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_KNOWN_OPCODES = {int(op) for op in Opcode}


class RecoverError(Exception):
    """The input cannot be recovered at all (missing, not MCAP) or the output cannot be written."""


class TolerantReader:
    """Iterate `(schema, channel, message)` over whatever is readable in a possibly damaged MCAP file.

    After iteration: `error` says why reading stopped early (None if the file ended in a footer or at a
    clean record boundary), `good_offset` is the end of the last complete record, `file_size` the size,
    `complete` whether a footer was reached; `header`, `metadata` and `attachments` hold those records.
    Messages whose channel was never defined are counted in `orphans` and skipped.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.error: str | None = None
        self.good_offset = 0
        self.file_size = 0
        self.complete = False
        self.header: Header | None = None
        self.metadata: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.messages = 0
        self.chunks = 0
        self.orphans = 0
        self._used = False

    @property
    def bytes_discarded(self) -> int:
        return self.file_size - self.good_offset

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in self.records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    self.orphans += 1
                    continue
                self.messages += 1
                yield (schemas.get(channel.schema_id) if channel.schema_id else None), channel, record

    def records(self) -> Iterator[Header | Schema | Channel | Message | Metadata | Attachment]:
        """The data-section records in file order, chunks opened; index/summary records are skipped.
        Stops at the footer or at the first torn or corrupt record."""
        if self._used:
            raise RuntimeError("a TolerantReader reads its file once")
        self._used = True
        try:
            fh = open(self.path, "rb")
        except OSError as err:
            raise RecoverError(f"cannot open {self.path}: {err.strerror or err}") from err
        with fh:
            self.file_size = os.fstat(fh.fileno()).st_size
            magic = fh.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC[: len(magic)]:
                raise RecoverError(f"{self.path} is not an MCAP file (bad magic {magic[:8]!r})")
            if len(magic) < len(MCAP_MAGIC):
                self.error = f"file ends inside the magic ({len(magic)} bytes)"
                return
            self.good_offset = offset = len(MCAP_MAGIC)
            while True:
                head = fh.read(9)
                if not head:
                    return  # clean end at a record boundary, just no footer
                if len(head) < 9:
                    self.error = f"torn record header at offset {offset}"
                    return
                opcode, length = struct.unpack("<BQ", head)
                if opcode not in _KNOWN_OPCODES and opcode < 0x80:
                    self.error = f"invalid opcode 0x{opcode:02x} at offset {offset}"
                    return
                if length > self.file_size - offset - 9:
                    self.error = (f"torn {_opname(opcode)} record at offset {offset}: needs {length} bytes, "
                                  f"{self.file_size - offset - 9} present")
                    return
                body = fh.read(length)
                try:
                    parsed = _parse(head + body)
                    chunk_records = breakup_chunk(parsed, validate_crc=True) if isinstance(parsed, Chunk) else None
                except Exception as err:  # noqa: BLE001 - any failure to parse file bytes means "corrupt"
                    # (McapError, struct.error, UnicodeDecodeError, zstd/lz4 errors, CRC mismatch, ...)
                    self.error = f"corrupt {_opname(opcode)} record at offset {offset}: {err}"
                    return
                offset += 9 + length
                self.good_offset = offset
                if chunk_records is not None:
                    self.chunks += 1
                    yield from chunk_records
                elif isinstance(parsed, Header):
                    self.header = parsed
                    yield parsed
                elif isinstance(parsed, Metadata):
                    self.metadata.append(parsed)
                    yield parsed
                elif isinstance(parsed, Attachment):
                    self.attachments.append(parsed)
                    yield parsed
                elif isinstance(parsed, (Schema, Channel, Message)):
                    yield parsed
                elif isinstance(parsed, Footer):
                    self.complete = True
                    self.good_offset = self.file_size  # the closing magic belongs to the footer
                    return
                # Indexes, statistics, summary offsets, DataEnd: rebuilt by the writer, not copied.


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"opcode 0x{opcode:02x}"


def _parse(record: bytes):
    """One complete record parsed by the reference stream reader (None for a skipped, unknown opcode)."""
    reader = StreamReader(io.BytesIO(record), skip_magic=True, emit_chunks=True,
                          record_size_limit=len(record))
    for parsed in reader.records:
        return parsed
    return None


def read_messages_tolerant(path: str | os.PathLike) -> TolerantReader:
    """An iterable of `(schema, channel, message)` over the readable part of `path`; read its `error`
    (None if nothing was wrong), `good_offset` and `bytes_discarded` after iterating."""
    return TolerantReader(path)


@dataclasses.dataclass(frozen=True)
class RecoverReport:
    source: Path
    output: Path
    messages_recovered: int
    chunks_recovered: int
    metadata_recovered: int
    attachments_recovered: int
    bytes_total: int
    bytes_kept: int  # the readable prefix of the source
    bytes_discarded: int  # after the last complete record (0 for an intact file)
    complete: bool  # the source already had a footer
    error: str | None  # why reading stopped early
    orphan_messages: int = 0

    def summary(self) -> str:
        state = "intact (had a footer)" if self.complete else "truncated"
        lines = [
            f"{self.source}: {state}, {self.bytes_total} bytes",
            f"recovered {self.messages_recovered} messages in {self.chunks_recovered} chunks, "
            f"{self.metadata_recovered} metadata, {self.attachments_recovered} attachments -> {self.output}",
            f"kept {self.bytes_kept} bytes, discarded {self.bytes_discarded} bytes",
        ]
        if self.error:
            lines.append(f"stopped at: {self.error}")
        if self.orphan_messages:
            lines.append(f"skipped {self.orphan_messages} messages whose channel record was lost")
        return "\n".join(lines)


def default_output(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered.mcap")


def recover(path: str | os.PathLike, out_path: str | os.PathLike | None = None, *,
            force: bool = False) -> RecoverReport:
    """Write a valid, indexed copy of everything readable in `path` to `out_path` (default
    `<stem>.recovered.mcap`; `out_path == path` replaces the source atomically). The source is never
    modified otherwise. Raises RecoverError if `path` is missing or not MCAP, or `out_path` exists
    (unless `force`)."""
    src = Path(path)
    out = Path(out_path) if out_path is not None else default_output(src)
    in_place = out.exists() and src.exists() and os.path.samefile(src, out)
    if out.exists() and not (force or in_place):
        raise RecoverError(f"{out} exists (use --force to overwrite)")
    if not src.is_file():
        raise RecoverError(f"{src}: no such file")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    reader = TolerantReader(src)
    try:
        with open(tmp, "wb") as fh:
            writer = _copy(reader, fh)
            writer.finish()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    except RecoverError:
        _unlink(tmp)
        raise
    except OSError as err:
        _unlink(tmp)
        raise RecoverError(f"cannot write {out}: {err}") from err
    report = RecoverReport(
        source=src, output=out, messages_recovered=reader.messages, chunks_recovered=reader.chunks,
        metadata_recovered=len(reader.metadata), attachments_recovered=len(reader.attachments),
        bytes_total=reader.file_size, bytes_kept=reader.good_offset, bytes_discarded=reader.bytes_discarded,
        complete=reader.complete, error=reader.error, orphan_messages=reader.orphans)
    log.info("recovered %s -> %s: %d messages, %d bytes discarded", src, out, report.messages_recovered,
             report.bytes_discarded)
    return report


def _copy(reader: TolerantReader, fh) -> Writer:
    from bridge.recorder import LIBRARY  # the same library string a recording carries by default

    writer = Writer(fh, compression=CompressionType.ZSTD)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    started = False

    def start(header: Header | None) -> None:
        nonlocal started
        if not started:
            writer.start(profile=header.profile if header else "", library=(header.library if header else "")
                         or LIBRARY)
            started = True

    for record in reader.records():
        if isinstance(record, Header):
            start(record)
            continue
        start(None)
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_ids:
                sid = schema_ids.get(record.schema_id, 0) if record.schema_id else 0
                channel_ids[record.id] = writer.register_channel(record.topic, record.message_encoding, sid,
                                                                 dict(record.metadata))
        elif isinstance(record, Message):
            cid = channel_ids.get(record.channel_id)
            if cid is None:
                reader.orphans += 1
                continue
            reader.messages += 1
            writer.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                  record.data)
    start(None)
    return writer


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def cli(argv: list[str], prog: str = "armbridge recover") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=(
        "Restore a valid, indexed MCAP from a truncated or damaged recording: every complete record "
        "up to the first torn or corrupt one is kept. The original is left untouched unless --in-place."))
    ap.add_argument("file", type=Path, help="the damaged .mcap file")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("-o", "--output", type=Path, help="output file (default: FILE's stem + .recovered.mcap)")
    group.add_argument("--in-place", action="store_true", help="replace FILE (atomically) with the recovered file")
    ap.add_argument("--force", action="store_true", help="overwrite an existing output file")
    args = ap.parse_args(argv)
    out = args.file if args.in_place else args.output
    try:
        report = recover(args.file, out, force=args.force)
    except RecoverError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
