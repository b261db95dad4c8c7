"""Rebuild a valid, indexed MCAP from whatever is readable in a damaged or truncated recording.

    armbridge recover FILE [-o OUT | --in-place] [--force] [--max-chunk-mib N]

The file is walked by `armbridge.recorder.scan`, the scanner the session reader uses too: a damaged chunk or
byte range is skipped and reading resumes at the next whole record; schemas and channels come from the
summary (when its CRC matches) as well as from every chunk, so losing the chunk that defined a channel
loses only that chunk's messages; a chunk declaring more than `--max-chunk-mib` uncompressed is
skipped, never inflated. Every record read (schemas, channels, messages, metadata, attachments) is
written in file order by the recorder's own writer core (`armbridge.recorder.writer.McapFile`), which adds
chunk and message indexes, statistics and the summary. The output is checked before it is put in place:
its statistics (read by mcap's reader) must count every record read, and with --in-place every message
is read back.

The source is never modified. `--in-place` keeps the original beside FILE as `<stem>.original.mcap`
(a hard link: no copy, no window in which neither exists), then moves the verified result into FILE's
place.

Exit status: 0 the input was whole (its data section all there, nothing in it lost) and everything
was copied; 3 the input was cut short or damaged: the output holds everything readable, and the
summary says what was kept and what was lost (messages, damaged chunks, byte ranges); 1 nothing was
written (missing, empty or not MCAP, nothing readable, output not writable, verification failed);
2 bad arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import logging
import os
import shutil
import sys
from pathlib import Path
from typing import Iterator

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema, Statistics

from armbridge.recorder.scan import (
    MAX_CHUNK_BYTES,
    MESSAGE_HEADER,
    MESSAGES,
    MiB,
    RECORD,
    ReadError,
    Scan,
    map_file,
    not_mcap,
    read_summary,
)
from armbridge.recorder.writer import LIBRARY, McapFile

log = logging.getLogger(__name__)

#: Uncompressed size at which the output's chunks are closed: the recorder's default chunk size.
CHUNK_BYTES = MiB
#: Messages whose channel is not known yet (defined later in the file) wait here, up to this many
#: bytes; beyond it they are counted as orphans. Files written by mcap or the recorder define every
#: channel before its messages, so this fills only when the defining chunk was lost without a summary.
ORPHAN_BUFFER_BYTES = 64 * MiB
EXIT_WHOLE, EXIT_FAILED, EXIT_LOST = 0, 1, 3


class RecoverError(Exception):
    """Nothing was recovered: the input is missing, empty, not MCAP or holds nothing readable, or the
    output cannot be written or did not verify. Nothing was replaced."""


class TolerantReader:
    """Iterate `(schema, channel, message)` over whatever is readable in a possibly damaged MCAP file;
    `records()` gives every readable record instead (schemas and channels before the messages that
    use them, metadata, attachments), in file order.

    After iteration: `damage` (ReadError per damaged place; `error` is the first one's text, None if
    nothing was wrong), `whole` (the data section was all there and nothing in it was lost),
    `complete` (a footer was reached), `good_offset` (end of the last whole record; `bytes_discarded`
    is what follows it), `file_size`, `messages`, `chunks`, `chunks_damaged`, `messages_lost` (at
    least; from the message indexes after damaged chunks), `orphans` (messages whose channel was
    never defined readably), `statistics` (from a whole summary, else None); `header`, `metadata`,
    `attachments`, `schemas`, `channels` hold those records.
    """

    def __init__(self, path: str | os.PathLike, *, max_chunk_bytes: int = MAX_CHUNK_BYTES) -> None:
        self.path = Path(path)
        self.max_chunk_bytes = max_chunk_bytes
        self.damage: list[ReadError] = []
        self.file_size = 0
        self.good_offset = 0
        self.complete = False
        self.data_end = False
        self.statistics: Statistics | None = None
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.attachments: list[Attachment] = []
        self.messages = 0
        self.chunks = 0
        self.chunks_damaged = 0
        self.messages_lost = 0
        self.orphans = 0
        self._data = None
        self._used = False

    @property
    def error(self) -> str | None:
        return self.damage[0].message if self.damage else None

    @property
    def whole(self) -> bool:
        return self.data_end and not any(e.data for e in self.damage)

    @property
    def bytes_discarded(self) -> int:
        return self.file_size - self.good_offset

    @property
    def readable(self) -> bool:
        """Anything beyond the header was read."""
        return bool(self.messages or self.metadata or self.attachments or self.channels or self.schemas)

    def open(self) -> None:
        """Map the file and check that it is MCAP (RecoverError otherwise); `records()` does it too."""
        if self._data is not None:
            return
        if not self.path.exists():
            raise RecoverError(f"{self.path}: no such file")
        if not self.path.is_file():
            raise RecoverError(f"{self.path}: not a regular file")
        try:
            data = map_file(self.path)
        except (OSError, ValueError) as err:
            raise RecoverError(f"cannot read {self.path}: {getattr(err, 'strerror', None) or err}") from err
        why = not_mcap(data)
        if why:
            raise RecoverError(f"{self.path}: not an MCAP file ({why})")
        self._data = data
        self.file_size = len(data)

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        for record in self.records():
            if isinstance(record, Message):
                channel = self.channels[record.channel_id]
                yield self.schemas.get(channel.schema_id) if channel.schema_id else None, channel, record

    def records(self) -> Iterator[Header | Schema | Channel | Message | Metadata | Attachment]:
        if self._used:
            raise RuntimeError("a TolerantReader reads its file once")
        self._used = True
        self.open()
        data, path = self._data, str(self.path)
        summary = read_summary(data, path, self.damage)
        self.statistics = summary.statistics if summary else None
        scan = Scan(data, path, self.damage, max_chunk_bytes=self.max_chunk_bytes)
        waiting: dict[int, list[Message]] = {}  # channel id -> messages before their channel
        waiting_bytes = 0
        known_first = list(summary.schemas.values()) + list(summary.channels.values()) if summary else []
        try:
            for item in scan.items():
                if item[0] == RECORD and isinstance(item[2], Header):
                    self.header = item[2]
                    yield item[2]
                    continue
                if known_first:  # after the header: what the summary defines, before any message
                    for record in known_first:
                        yield from self._define(record, waiting)
                    known_first = []
                if item[0] == MESSAGES:
                    _, buf, offsets, chunk = item
                    hdr, body = scan.message_table(buf, offsets, chunk)
                    for (length, cid, seq, log_time, pub_time), start in zip(hdr.tolist(), body.tolist()):
                        msg = Message(channel_id=cid, log_time=log_time, publish_time=pub_time, sequence=seq,
                                      data=bytes(buf[start:start + length - MESSAGE_HEADER]))
                        if cid in self.channels:
                            self.messages += 1
                            yield msg
                        elif waiting_bytes + len(msg.data) <= ORPHAN_BUFFER_BYTES:
                            waiting.setdefault(cid, []).append(msg)
                            waiting_bytes += len(msg.data)
                        else:
                            self.orphans += 1
                elif item[0] == RECORD:
                    record = item[2]
                    if isinstance(record, (Schema, Channel)):
                        yield from self._define(record, waiting)
                    elif isinstance(record, Metadata):
                        self.metadata.append(record)
                        yield record
                    elif isinstance(record, Attachment):
                        self.attachments.append(record)
                        yield record
            for record in known_first:  # a file with nothing but a header and a summary
                yield from self._define(record, waiting)
        finally:
            self.good_offset = scan.readable_end
            self.complete = scan.footer
            self.data_end = scan.data_end
            self.chunks = scan.chunks
            self.chunks_damaged = scan.chunks_damaged
            self.messages_lost = scan.messages_lost
            lost = sum(len(v) for v in waiting.values())
            if lost:
                self.orphans += lost
                scan.err(-1, f"{lost} message(s) on channels whose definition was lost (damaged chunk, no "
                         f"usable summary): channel id(s) {sorted(waiting)}; skipped")
            self._data = None

    def _define(self, record: Schema | Channel, waiting: dict) -> Iterator:
        if isinstance(record, Schema):
            if record.id not in self.schemas:
                self.schemas[record.id] = record
                yield record
            return
        if record.id in self.channels:
            return
        self.channels[record.id] = record
        yield record
        for msg in waiting.pop(record.id, ()):
            self.messages += 1
            yield msg


def read_messages_tolerant(path: str | os.PathLike) -> TolerantReader:
    """An iterable of `(schema, channel, message)` over the readable part of `path`; read its `error`
    (None if nothing was wrong), `damage`, `good_offset` and `bytes_discarded` after iterating."""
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
    bytes_kept: int  # bytes of the source that were read as whole records
    bytes_discarded: int  # data-section bytes in damaged ranges, torn tail included
    complete: bool  # the source had a footer
    error: str | None  # the first damage found, None if there was none
    orphan_messages: int = 0
    damage: tuple = ()  # ReadError per damaged place
    whole: bool = False  # the source's data section was all there and nothing in it was lost
    chunks_damaged: int = 0
    messages_lost: int = 0  # at least this many (exactly, when messages_expected is known)
    messages_expected: int | None = None  # the source's own statistics, when its summary was whole
    original: Path | None = None  # where --in-place kept the original

    @property
    def lost(self) -> bool:
        """Whether anything recorded is missing from the output (or may be: a file cut short)."""
        return not self.whole or self.messages_lost > 0

    @property
    def exit_status(self) -> int:
        return EXIT_LOST if self.lost else EXIT_WHOLE

    def summary(self) -> str:
        tail = next((e for e in self.damage if e.data and e.end == self.bytes_total
                     and "nothing readable after it" in e.message), None)
        inner = [e for e in self.damage if e.data and e is not tail]
        if not self.lost:
            state = "whole (nothing lost)" + ("" if not self.damage else "; damage only in indexes, summary "
                                              "or footer, which are rebuilt")
        elif inner:
            state = "DAMAGED"
        elif tail is not None:
            state = f"CUT SHORT at byte {tail.offset} (a crash, or still being written)"
        else:
            state = "CUT SHORT (no data-end record: a crash, or still being written)"
        lines = [
            f"{self.source}: {state}, {self.bytes_total} bytes",
            f"recovered {self.messages_recovered} messages in {self.chunks_recovered} chunks, "
            f"{self.metadata_recovered} metadata, {self.attachments_recovered} attachments -> {self.output}",
        ]
        if self.messages_expected is not None:
            lines.append(f"lost {self.messages_lost} of the {self.messages_expected} messages the file's "
                         "statistics count")
        elif self.lost:
            known = (f"at least {self.messages_lost} messages (message indexes of damaged chunks, orphans)"
                     if self.messages_lost else "an unknown number of messages")
            lines.append(f"lost {known}; what the unreadable ranges and the missing end held is not indexed")
        else:
            lines.append("lost nothing")
        if self.chunks_damaged:
            lines.append(f"{self.chunks_damaged} chunk(s) unreadable")
        if self.orphan_messages:
            lines.append(f"skipped {self.orphan_messages} messages whose channel record was lost")
        lines.append(f"kept {self.bytes_kept} bytes, discarded {self.bytes_discarded} bytes")
        for e in self.damage:
            where = f"bytes {e.offset}-{e.end}" if e.end is not None and e.end > e.offset else (
                f"byte {e.offset}" if e.offset >= 0 else "file")
            lines.append(f"  {'damaged' if e.data else 'note'}: {where}: {e.message}")
        if self.original is not None:
            lines.append(f"original kept as {self.original}")
        return "\n".join(lines)


def default_output(path: Path) -> Path:
    return path.with_name(f"{path.stem}.recovered.mcap")


def recover(path: str | os.PathLike, out_path: str | os.PathLike | None = None, *, force: bool = False,
            max_chunk_bytes: int = MAX_CHUNK_BYTES) -> RecoverReport:
    """Write a valid, indexed copy of everything readable in `path` to `out_path` (default
    `<stem>.recovered.mcap`). `out_path` naming the source itself means in place: the original is
    kept as `<stem>.original.mcap` and the result, once read back and found to hold every record that
    was readable, takes the source's name. Raises RecoverError (and writes nothing) if the source is
    missing, empty, not MCAP or holds nothing readable, if `out_path` exists (unless `force`), or if
    the output cannot be written or does not verify."""
    src = Path(path)
    out = Path(out_path) if out_path is not None else default_output(src)
    reader = TolerantReader(src, max_chunk_bytes=max_chunk_bytes)
    reader.open()
    in_place = out.exists() and os.path.samefile(src, out)
    if out.exists() and not (force or in_place):
        raise RecoverError(f"{out} exists (use --force to overwrite)")
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    original = None
    try:
        _unlink(tmp)  # left by an interrupted run that had this pid
        _copy(reader, tmp)
        if not reader.readable:
            raise RecoverError(f"{src}: nothing readable"
                               + (f" ({reader.error})" if reader.error else " beyond its header")
                               + "; nothing written")
        _verify(tmp, reader, full=in_place)
        if in_place:
            original = _keep_original(src)
        os.replace(tmp, out)
        _fsync_dir(out.parent)
    except RecoverError:
        _unlink(tmp)
        raise
    except OSError as err:
        _unlink(tmp)
        raise RecoverError(f"cannot write {out}: {err.strerror or err}") from err
    discarded = _union_bytes([e for e in reader.damage if e.data])
    st = reader.statistics
    if st is not None:  # a whole summary (its CRC matched) says exactly what the file held
        expected = st.message_count
        lost = max(0, expected - reader.messages)
        whole = not lost and len(reader.metadata) >= st.metadata_count and \
            len(reader.attachments) >= st.attachment_count
    else:
        expected, lost, whole = None, reader.messages_lost + reader.orphans, reader.whole
    report = RecoverReport(
        source=src, output=out, messages_recovered=reader.messages, chunks_recovered=reader.chunks,
        metadata_recovered=len(reader.metadata), attachments_recovered=len(reader.attachments),
        bytes_total=reader.file_size, bytes_kept=reader.file_size - discarded, bytes_discarded=discarded,
        complete=reader.complete, error=reader.error, orphan_messages=reader.orphans,
        damage=tuple(reader.damage), whole=whole, chunks_damaged=reader.chunks_damaged,
        messages_lost=lost, messages_expected=expected, original=original)
    log.info("recovered %s -> %s: %d messages, %d bytes discarded%s", src, out, report.messages_recovered,
             report.bytes_discarded, f", original kept as {original}" if original else "")
    return report


def _copy(reader: TolerantReader, path: Path) -> None:
    """Write every record the reader yields to a new file at `path` (finished, fsync'ed). Raises OSError."""
    out = McapFile(path)
    try:
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        started = False
        for record in reader.records():
            if not started:
                header = record if isinstance(record, Header) else None
                out.start(profile=header.profile if header else "",
                          library=(header.library if header else "") or LIBRARY)
                started = True
            if isinstance(record, Schema):
                schema_ids[record.id] = out.add_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                # a channel whose schema was lost keeps its messages, schemaless
                channel_ids[record.id] = out.add_channel(record.topic, record.message_encoding,
                                                         schema_ids.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message):
                out.add_message(channel_ids[record.channel_id], record.log_time, record.publish_time, record.data,
                                record.sequence)
                if out.chunk_size >= CHUNK_BYTES:
                    out.flush_chunk()
            elif isinstance(record, Metadata):
                out.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                out.add_attachment(record.name, record.media_type, record.data, record.log_time, record.create_time)
        if not started:
            out.start(library=LIBRARY)
        out.finish()
    finally:
        out.close()


def _verify(path: Path, reader: TolerantReader, full: bool) -> None:
    """The rebuilt file must say it holds every record read (its summary, read by the reference
    reader), and with `full` also hold them (every message read back, CRCs checked)."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        st = summary.statistics if summary else None
        counts = (st.message_count, st.metadata_count, st.attachment_count) if st else None
    except Exception as err:  # noqa: BLE001 - the reference reader raises its own types
        raise RecoverError(f"the rebuilt file does not read back ({err}); nothing replaced") from err
    want = (reader.messages, len(reader.metadata), len(reader.attachments))
    if counts != want:
        raise RecoverError(f"the rebuilt file counts {counts} (messages, metadata, attachments), {want} were "
                           "read; nothing replaced")
    if full:
        check = TolerantReader(path, max_chunk_bytes=max(reader.max_chunk_bytes, MAX_CHUNK_BYTES))
        n = sum(1 for _ in check)
        if n != reader.messages or check.damage:
            raise RecoverError(f"the rebuilt file reads back {n} of {reader.messages} messages"
                               + (f" ({check.error})" if check.error else "") + "; nothing replaced")


def _keep_original(src: Path) -> Path:
    """Keep the source under `<stem>.original.mcap` (-1, -2, ... if taken): a hard link, else a copy."""
    for k in itertools.count():
        keep = src.with_name(f"{src.stem}.original{'' if k == 0 else f'-{k}'}.mcap")
        try:
            os.link(src, keep)
            return keep
        except FileExistsError:
            continue
        except OSError:  # no hard links on this filesystem: copy, exclusively
            try:
                with open(src, "rb") as a, open(keep, "xb") as b:
                    shutil.copyfileobj(a, b, 1 << 20)
                    b.flush()
                    os.fsync(b.fileno())
                return keep
            except FileExistsError:
                continue
    raise AssertionError("unreachable")


def _union_bytes(damage: list[ReadError]) -> int:
    spans = sorted((e.offset, e.end) for e in damage if e.end is not None and e.end > e.offset >= 0)
    total, reach = 0, -1
    for a, b in spans:
        if b > reach:
            total += b - max(a, reach)
            reach = b
    return total


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def cli(argv: list[str], prog: str = "armbridge recover") -> int:
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Rebuild a valid, indexed MCAP from everything readable in a truncated or damaged recording: "
            "a damaged chunk or byte range is skipped and reading resumes after it. The original is never "
            "modified; the printed summary says what was kept and what was lost."),
        epilog=("exit status: 0 the input was whole, everything copied; 3 the input was cut short or "
                "damaged, everything readable copied (see the summary); 1 nothing written; 2 bad arguments"))
    ap.add_argument("file", type=Path, help="the damaged .mcap file")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("-o", "--output", type=Path, help="output file (default: FILE's stem + .recovered.mcap)")
    group.add_argument("--in-place", action="store_true",
                       help="put the result in FILE's place, keeping the original beside it as "
                            "STEM.original.mcap; the result is written to a temporary file and read back "
                            "first, and FILE is replaced only if it holds every record that was readable")
    ap.add_argument("--force", action="store_true", help="overwrite an existing output file")
    ap.add_argument("--max-chunk-mib", type=float, default=MAX_CHUNK_BYTES / MiB, metavar="MIB",
                    help="skip (do not inflate) a chunk declaring more uncompressed MiB than this "
                         "(default %(default)g): bounds the memory a damaged or hostile file can take")
    args = ap.parse_args(argv)
    if not args.max_chunk_mib > 0:
        ap.error("--max-chunk-mib must be > 0")
    out = args.file if args.in_place else args.output
    try:
        report = recover(args.file, out, force=args.force, max_chunk_bytes=int(args.max_chunk_mib * MiB))
    except RecoverError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return EXIT_FAILED
    print(report.summary())
    return report.exit_status
