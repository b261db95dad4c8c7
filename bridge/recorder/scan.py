"""The one MCAP record scanner: what is readable in a recording, whole or damaged.

Both readers of recordings walk files with it: the session reader (`armbridge.offline.recording.load_session`,
behind `analyze`, `replay`, `export`, `view`) and `armbridge recover` (`armbridge.recorder.recover`). It yields
what it finds in file order; what to keep is the caller's business:

    scan = Scan(data, path)                 # data: bytes or an mmap, starting with the MCAP magic
    for item in scan.items():
        MESSAGES, buf, offsets, chunk       # a run of message records: their starts in buf, and the
                                            # file offset of their chunk (None: top level, buf is data)
        RECORD, offset, record              # an mcap.records object: Header, Schema, Channel, Metadata,
                                            # Attachment, Statistics, DataEnd, Footer (indexes are skipped)
        CHUNK, offset, end, deferred        # a chunk begins (its records follow), or with
                                            # defer_chunks=True its span, to be read by `chunk_items`
    scan.errors                             # ReadError per damaged place, with its byte range

Why not mcap's StreamReader: it stops at the first bad byte (one flipped bit lost a whole recording),
inflates a chunk to whatever its header declares (a 16 KiB chunk took 512 MiB), and builds a dataclass
per message (several µs; an hour at 1 kHz holds ~30 M records). Record layouts still come from `mcap`:
opcodes, magic and every record's fields are parsed by `mcap.records`; only the two hot layouts, the
message header (the writer core's `MESSAGE_HEAD`) and the chunk header, are read here with struct.

Damage:
- A record's bounds are trusted only if its own fields add up to its length (a chunk's compression name
  and compressed size, every other record parsed by mcap; a record parsed with bytes left over is
  accepted only if another record starts right after it). A record that fails stops the walk there;
  the walk resumes at the next byte where a whole record starts: a known opcode and a length inside
  the file, and a chunk whose fields add up, a footer followed by the closing magic, or any other
  record that parses and is followed by another plausible one.
- A chunk with damaged content (CRC mismatch, undecodable, not its declared size, unknown compression,
  a declared size above `max_chunk_bytes`) is skipped alone, since its bounds are still known; the
  message index records after it say how many messages it held.
- The same chunk twice (same times, sizes and CRC) is read once.
- Decompression never produces more than the declared size, which is bounded by `max_chunk_bytes`:
  a lying header cannot allocate more memory than that.
- The summary (`read_summary`) is used only if the footer's CRC over it matches.
Each problem becomes a `ReadError` with its byte range and whether recorded data may be lost there
(`data=False` for indexes, the summary, the footer, a duplicate).
"""

from __future__ import annotations

import io
import logging
import mmap
import os
import re
import struct
import zlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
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
from mcap.writer import MCAP0_MAGIC as MAGIC

from armbridge.recorder.writer import MESSAGE_HEAD

log = logging.getLogger(__name__)

MiB = 1 << 20
#: Largest uncompressed chunk read by default: the recorder and mcap's Writer write ~1 MiB chunks, so
#: this leaves room for other writers while bounding what a damaged or hostile header can allocate.
MAX_CHUNK_BYTES = 64 * MiB

#: Files above this are memory-mapped rather than read: the scan touches only what it needs (chunk
#: headers, when chunks are read in parallel) and an hour-long file is not copied into memory.
MMAP_MIN_BYTES = 64 * MiB

MESSAGES, RECORD, CHUNK = "messages", "record", "chunk"

KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_OP_MESSAGE = int(Opcode.MESSAGE)
#: Records that belong in the summary section only: one of them in the data section is a damaged opcode.
_SUMMARY_ONLY = frozenset({Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX,
                           Opcode.STATISTICS, Opcode.SUMMARY_OFFSET})
_PARSERS = {Opcode.HEADER: Header, Opcode.FOOTER: Footer, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
            Opcode.MESSAGE_INDEX: MessageIndex, Opcode.CHUNK_INDEX: ChunkIndex, Opcode.ATTACHMENT: Attachment,
            Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.STATISTICS: Statistics, Opcode.METADATA: Metadata,
            Opcode.METADATA_INDEX: MetadataIndex, Opcode.SUMMARY_OFFSET: SummaryOffset,
            Opcode.DATA_END: DataEnd}
_YIELDED = (Header, Schema, Channel, Metadata, Attachment, Statistics, DataEnd, Footer)

#: Message record after opcode: record length u64, channel id u16, sequence u32, log time u64,
#: publish time u64 (mcap.records.Message), then the data. MESSAGE_HEADER: the bytes of those fields
#: that the record length counts.
MESSAGE_HEADER = MESSAGE_HEAD.size - 9
MESSAGE_DTYPE = np.dtype([("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")])
assert MESSAGE_DTYPE.itemsize == MESSAGE_HEAD.size - 1
_CHUNK_HEAD = struct.Struct("<QQQII")  # message start/end time, uncompressed size, CRC, compression length
_u64 = struct.Struct("<Q").unpack_from
_u32 = struct.Struct("<I").unpack_from
# A position where a record may start: a known opcode and a length below 4 GiB (no chunk is read above
# max_chunk_bytes anyway). Zero-width, so overlapping candidates are all found.
_CANDIDATE = re.compile(b"(?=[" + re.escape(bytes(sorted(KNOWN_OPCODES))) + b"].{4}\x00\x00\x00\x00)", re.DOTALL)


@dataclass(frozen=True)
class ReadError:
    """Damage found while reading: the file, where (byte offset, and the end of the range when known),
    what was wrong, and whether recorded data may be lost there."""

    path: str
    offset: int
    message: str
    end: int | None = None
    data: bool = True

    def __str__(self) -> str:
        if self.end is not None and self.end > self.offset:
            return f"{self.path}: at bytes {self.offset}-{self.end}: {self.message}"
        return f"{self.path}: at byte {self.offset}: {self.message}"


class ChunkDamage(Exception):
    """A chunk's content cannot be used; its bounds are fine."""


def map_file(path, mmap_min_bytes: int = MMAP_MIN_BYTES):
    """The bytes of a file: read, or memory-mapped above `mmap_min_bytes`. Raises OSError."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > mmap_min_bytes:
            return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        return fh.read()


def not_mcap(data) -> str | None:
    """Why `data` is not an MCAP file at all (None if it starts with the magic)."""
    if not len(data):
        return "empty: 0 bytes"
    if bytes(data[:len(MAGIC)]) == MAGIC:
        return None
    if len(data) < len(MAGIC) and MAGIC.startswith(bytes(data)):
        return f"the file ends inside the MCAP magic ({len(data)} bytes)"
    return f"does not start with the MCAP magic (starts {bytes(data[:8])!r})"


def opcode_name(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"opcode 0x{op:02x}"


class _Exact(ReadDataStream):
    """mcap's record parsers read from this: a field running past the record is an error (the stock
    stream hands back whatever bytes are left)."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise ValueError("a field runs past the end of the record")
        return data


def parse_record(op: int, body) -> tuple[object | None, str | None, bool]:
    """`(record, problem, leftover)` for a non-message, non-chunk record body parsed by mcap.records:
    problem says why it could not be parsed (record None); leftover is True when bytes remained
    after its fields (a newer writer's extra fields, or a damaged length)."""
    cls = _PARSERS.get(op)
    if cls is None:
        return None, None, False
    raw = bytes(body)
    stream = _Exact(io.BytesIO(raw))
    try:
        record = cls.read(stream)
    except Exception as err:  # noqa: BLE001 - struct.error, UnicodeDecodeError, mcap's EndOfFile, ...
        return None, str(err) or type(err).__name__, False
    if op == Opcode.ATTACHMENT:  # mcap reads its CRC as a field without checking it
        crc = _u32(raw, len(raw) - 4)[0]
        if crc and zlib.crc32(raw[:-4]) != crc:
            return None, "attachment CRC mismatch", False
    return record, None, stream.count != len(raw)


def chunk_fields(buf, body: int, nxt: int):
    """`(start, end, uncompressed size, crc, compression, data start, data end)` of the chunk record
    whose body is buf[body:nxt], or None if its fields do not add up to exactly that length."""
    if body + 40 > nxt:
        return None
    start, stop, usize, crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
    p = body + 32 + clen
    if p + 8 > nxt or p + 8 + _u64(buf, p)[0] != nxt:
        return None
    try:
        compression = bytes(buf[body + 32:p]).decode("ascii")
    except UnicodeDecodeError:
        return None
    return start, stop, usize, crc, compression, p + 8, nxt


def inflate(buf, fields, max_bytes: int = MAX_CHUNK_BYTES) -> bytes:
    """The records of a chunk, checked against its declared size and CRC; raises ChunkDamage. Never
    produces more than the declared size, and refuses a declared size above `max_bytes`."""
    _start, _stop, usize, crc, compression, d0, d1 = fields
    if usize > max_bytes:
        raise ChunkDamage(f"declares {usize} bytes uncompressed, above the limit of {max_bytes} "
                          "(max_chunk_bytes); not inflated")
    data = buf[d0:d1]
    try:
        if compression == "":
            inner = bytes(data)
        elif compression == "zstd":
            import zstandard
            # stream_reader: bounded output even when the frame header claims more (decompress() would
            # allocate the frame's claimed content size whatever max_output_size says)
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data), read_across_frames=True)
            inner = reader.read(usize + 1)
            while len(inner) <= usize and (more := reader.read(usize + 1 - len(inner))):
                inner += more
        elif compression == "lz4":
            import lz4.frame
            dec = lz4.frame.LZ4FrameDecompressor()
            inner = dec.decompress(bytes(data), max_length=usize + 1)
            if len(inner) <= usize and not dec.eof:
                raise ChunkDamage("lz4 data ends before its frame does")
        else:
            raise ChunkDamage(f"unknown compression {compression!r}")
    except ChunkDamage:
        raise
    except Exception as err:  # noqa: BLE001 - zstandard.ZstdError, lz4's RuntimeError, ...
        raise ChunkDamage(f"cannot be decompressed ({compression}): {err}") from err
    if len(inner) > usize:
        raise ChunkDamage(f"inflates to more than the {usize} bytes its header declares; stopped there")
    if len(inner) != usize:
        raise ChunkDamage(f"inflates to {len(inner)} bytes, its header declares {usize}")
    if crc and zlib.crc32(inner) != crc:
        raise ChunkDamage("CRC mismatch")
    return inner


class Scan:
    """One walk over the bytes of one MCAP file (`data` starts with the magic; the caller checks it).

    After `items()` is exhausted: `errors` (ReadError, also logged), `data_end` (the data-end record was
    reached: the data section is all there), `footer`, `readable_end` (end of the last whole top-level
    record), `chunks` read, `chunks_damaged`, `chunks_duplicate`, `messages_lost` (of damaged chunks,
    per their message indexes), `top_messages` (message records outside chunks).
    """

    def __init__(self, data, path: str, errors: list | None = None, *, max_chunk_bytes: int = MAX_CHUNK_BYTES,
                 defer_chunks: bool = False) -> None:
        self.data = data
        self.path = str(path)
        self.errors: list[ReadError] = [] if errors is None else errors
        self.max_chunk_bytes = max_chunk_bytes
        self.defer_chunks = defer_chunks
        self.data_end = False
        self.footer = False
        self.readable_end = len(MAGIC)
        self.chunks = 0
        self.chunks_damaged = 0
        self.chunks_duplicate = 0
        self.messages_lost = 0
        self.top_messages = 0
        self._seen: dict[tuple, int] = {}
        self._lost: list | None = None  # [offset, end, why, messages] of the damaged chunk being indexed
        self._indexing = False  # the last top-level record was a chunk or one of its message indexes

    def err(self, offset: int, message: str, end: int | None = None, data: bool = True) -> None:
        e = ReadError(self.path, offset, message, end, data)
        log.debug("%s", e)  # callers report errors (session.errors, recover's summary): no second copy
        self.errors.append(e)

    # -- the top level ----------------------------------------------------------------------------
    def items(self) -> Iterator[tuple]:
        data = self.data
        end = len(data)
        pos = len(MAGIC)
        while pos < end:
            stop = yield from self._walk(data, pos, end, 0, top=True)
            self._close_lost()
            if stop is None:
                break
            bad, why = stop
            in_data = not self.data_end
            nxt = self._resync(data, bad + 1, end)
            if nxt is None:
                self.err(bad, f"{why}; nothing readable after it", end, in_data)
                break
            self.err(bad, f"{why}; {nxt - bad} bytes skipped to the next whole record", nxt, in_data)
            pos = nxt
        self._close_lost()

    def chunk_items(self, buf, at: int = 0) -> Iterator[tuple]:
        """The items of one chunk record (buf holds the whole record, opcode first; `at` is its file
        offset), as `items()` yields them; damage is reported the same way. For deferred chunks."""
        fields = chunk_fields(buf, 9, len(buf))
        if fields is None:
            self.err(at, "chunk record whose fields do not match its length", at + len(buf))
            return
        yield from self._chunk(buf, 0, len(buf), fields, at)
        self._close_lost()

    def _walk(self, buf, pos: int, end: int, at: int, top: bool):
        """Yield the items of the records in buf[pos:end]; return None at a clean end or the footer, or
        (offset, why) at the first record whose bounds cannot be trusted. `at`: file offset of the chunk
        (inner walks) for messages."""
        while pos < end:
            if pos + 9 > end:
                return pos, f"truncated: torn record header ({end - pos} of 9 bytes)"
            op = buf[pos]
            if op == Opcode.MESSAGE:
                if top and self._indexing and _looks_like_message_index(buf, pos, end):
                    # an index record after its chunk whose opcode flipped to MESSAGE: not a message
                    nxt = pos + 9 + _u64(buf, pos + 1)[0]
                    self.err(pos, "message index record with a damaged opcode; skipped", nxt, False)
                    self.readable_end = pos = nxt
                    continue
                offsets, pos, why = _message_run(buf, pos, end)
                if offsets:
                    if top:
                        self.top_messages += len(offsets)
                        self._close_lost()
                        self._indexing = False
                        self.readable_end = pos
                    yield MESSAGES, buf, offsets, None if top else at
                if why:
                    return pos, why
                continue
            length = _u64(buf, pos + 1)[0]
            nxt = pos + 9 + length
            if op not in KNOWN_OPCODES and op < 0x80:
                return pos, f"invalid opcode 0x{op:02x}"
            if nxt > end:
                return pos, (f"truncated: torn {opcode_name(op)} record (needs {length} bytes, "
                             f"{end - pos - 9} present)")
            in_data = not top or not self.data_end  # damage here may cost recorded data
            if op == Opcode.CHUNK:
                fields = chunk_fields(buf, pos + 9, nxt) if top else None
                if fields is None:
                    return pos, ("chunk record whose fields do not match its length" if top
                                 else "chunk inside a chunk")
                self._close_lost()
                yield from self._chunk(buf, pos, nxt, fields, pos)
                self._indexing = True
            elif op >= 0x80:  # a private record: legal, but nothing this reader can copy or read
                self.err(at if not top else pos, f"record with the private opcode 0x{op:02x} skipped",
                         None if not top else nxt, in_data)
            elif op == Opcode.MESSAGE_INDEX:  # one entry per message: its layout checked, not parsed
                n = _message_index_entries(buf, pos, nxt)
                if n is None:
                    if not _plausible(buf, nxt, end):
                        return pos, "MESSAGE_INDEX record whose entries do not fill it"
                    self.err(pos, "malformed MESSAGE_INDEX record; skipped", nxt, False)
                elif top and self._lost is not None:
                    self._lost[3] += n
            else:
                record, why, leftover = parse_record(op, buf[pos + 9:nxt])
                if why is None and leftover and in_data:  # extra fields are tolerated in the summary only
                    why = f"{len(buf[pos + 9:nxt])} bytes, longer than its fields"
                if why is None and in_data and top and op in _SUMMARY_ONLY:
                    why = "a summary record in the data section (a damaged opcode?)"
                if why is None and op == Opcode.FOOTER and bytes(buf[nxt:nxt + len(MAGIC)]) != MAGIC:
                    why = "not followed by the closing magic"
                if why:
                    if not _plausible(buf, nxt, end):
                        return pos, f"{opcode_name(op)} record: {why}"
                    self.err(at if not top else pos, f"malformed {opcode_name(op)} record ({why}); skipped",
                             None if not top else nxt, in_data)
                elif isinstance(record, _YIELDED):
                    if top:
                        self._close_lost()
                        self._indexing = False
                    yield RECORD, pos if top else at, record
                    if isinstance(record, DataEnd) and top:
                        self.data_end = True
                    elif isinstance(record, Footer) and top:
                        self.footer = True
                        self.readable_end = nxt
                        if nxt + len(MAGIC) < end:
                            self.err(nxt + len(MAGIC), "bytes after the closing magic; ignored", end, False)
                        return None
                elif top:
                    self._indexing = False
            if top:
                self.readable_end = nxt
            pos = nxt
        return None

    def _chunk(self, buf, pos: int, nxt: int, fields, at: int):
        key = (fields[0], fields[1], fields[2], fields[3], fields[6] - fields[5])
        first = self._seen.setdefault(key, at)
        if first != at:
            self.chunks_duplicate += 1
            self.err(at, f"chunk duplicates the chunk at byte {first}; read once", at + nxt - pos, False)
            return
        if self.defer_chunks:
            if fields[2] > self.max_chunk_bytes:
                self._damaged(at, at + nxt - pos, f"declares {fields[2]} bytes uncompressed, above the limit of "
                              f"{self.max_chunk_bytes} (max_chunk_bytes); not inflated")
                return
            yield CHUNK, at, at + nxt - pos, True
            return
        try:
            inner = inflate(buf, fields, self.max_chunk_bytes)
        except ChunkDamage as err:
            self._damaged(at, at + nxt - pos, str(err))
            return
        self.chunks += 1
        yield CHUNK, at, at + nxt - pos, False
        stop = yield from self._walk(inner, 0, len(inner), at, top=False)
        if stop is not None:
            self.err(at, f"chunk: {stop[1]} at byte {stop[0]} of its {len(inner)} uncompressed bytes; "
                     "the rest of the chunk is skipped", at + nxt - pos)

    def _damaged(self, offset: int, end: int, why: str) -> None:
        self.chunks_damaged += 1
        self._lost = [offset, end, why, 0]

    def _close_lost(self) -> None:
        """Report the damaged chunk once the message indexes after it have said what it held."""
        if self._lost is None:
            return
        offset, end, why, n = self._lost
        self._lost = None
        self.messages_lost += n
        held = f"its {n} messages are lost (per its message index)" if n else "its messages are lost"
        self.err(offset, f"chunk {why}: {held}", end, True)

    def message_table(self, buf, offsets, chunk: int | None) -> tuple[np.ndarray, np.ndarray]:
        """The headers of a MESSAGES item's records decoded in one numpy pass: (MESSAGE_DTYPE array,
        offsets of each message's data in buf). A record shorter than a message header is dropped and
        reported."""
        off = np.asarray(offsets, dtype=np.int64)
        arr = np.frombuffer(buf, dtype=np.uint8)
        idx = off[:, None] + np.arange(1, 9 + MESSAGE_HEADER)
        if idx[-1, -1] >= len(arr):  # a last record too short for a header: garbage, dropped below
            idx = np.minimum(idx, len(arr) - 1)
        hdr = np.ascontiguousarray(arr[idx]).view(MESSAGE_DTYPE).reshape(-1)
        short = hdr["len"] < MESSAGE_HEADER
        if short.any():
            first = int(off[short][0])
            where = first if chunk is None else chunk
            self.err(where, f"{int(short.sum())} message record(s) shorter than a message header"
                     + ("" if chunk is None else f" in the chunk (first at byte {first} of its records)")
                     + "; skipped")
            hdr, off = hdr[~short], off[~short]
        return hdr, off + 9 + MESSAGE_HEADER

    # -- resynchronisation --------------------------------------------------------------------------
    def _resync(self, buf, start: int, end: int) -> int | None:
        """The first offset >= start where a whole record starts, or None."""
        for m in _CANDIDATE.finditer(buf, start, end):
            if _whole_record_at(buf, m.start(), end):
                return m.start()
        return None


def _message_run(buf, pos: int, end: int) -> tuple[list, int, str | None]:
    """The starts of the consecutive message records from pos, where the run ended, and why it
    stopped if a record is torn."""
    offsets: list[int] = []
    append = offsets.append
    u64 = _u64
    op = _OP_MESSAGE  # a plain int: comparing with the IntEnum member costs a third of the loop
    if end == len(buf):
        try:  # the hot path: one append per message; the end of the buffer ends the loop
            while buf[pos] == op:
                nxt = pos + 9 + u64(buf, pos + 1)[0]
                append(pos)
                pos = nxt
        except (IndexError, struct.error):
            pass
    else:
        while pos + 9 <= end and buf[pos] == op:
            append(pos)
            pos += 9 + _u64(buf, pos + 1)[0]
    if pos > end:
        pos = offsets.pop()
        return offsets, pos, (f"truncated: torn MESSAGE record (needs {_u64(buf, pos + 1)[0]} bytes, "
                              f"{end - pos - 9} present)")
    if pos < end and pos + 9 > end:
        return offsets, pos, f"truncated: torn record header ({end - pos} of 9 bytes)"
    return offsets, pos, None


def _message_index_entries(buf, p: int, nxt: int) -> int | None:
    """Entries of the message index record at p..nxt if its layout is exact (channel id u16, a byte
    count of 16-byte entries that fills the record, as mcap.records.MessageIndex), else None."""
    if nxt - p < 15:
        return None
    n = _u32(buf, p + 11)[0]
    return n // 16 if n == nxt - p - 15 and n % 16 == 0 else None


def _looks_like_message_index(buf, p: int, end: int) -> bool:
    """Whether the (message) record at p has a message index's exact layout, with entries."""
    nxt = p + 9 + _u64(buf, p + 1)[0]
    return nxt <= end and bool(_message_index_entries(buf, p, nxt))


def _plausible(buf, p: int, end: int) -> bool:
    """Whether a record could start at p (or the data ends there)."""
    if p == end:
        return True
    if p + 9 > end:
        return False
    op = buf[p]
    return (op in KNOWN_OPCODES or op >= 0x80) and p + 9 + _u64(buf, p + 1)[0] <= end


def _whole_record_at(buf, p: int, end: int) -> bool:
    """A strict test for resynchronising: a whole record starts at p."""
    if p + 9 > end:
        return False
    op = buf[p]
    length = _u64(buf, p + 1)[0]
    nxt = p + 9 + length
    if op not in KNOWN_OPCODES or nxt > end:
        return False
    if op == Opcode.CHUNK:
        return chunk_fields(buf, p + 9, nxt) is not None
    if op == Opcode.FOOTER:
        return length == 20 and bytes(buf[nxt:nxt + len(MAGIC)]) == MAGIC
    if op == Opcode.MESSAGE:
        ok = length >= MESSAGE_HEADER
    elif op == Opcode.MESSAGE_INDEX:
        ok = _message_index_entries(buf, p, nxt) is not None
    else:
        record, why, leftover = parse_record(op, buf[p + 9:nxt])
        ok = why is None and not leftover
    return ok and _plausible(buf, nxt, end)


@dataclass
class Summary:
    """What a whole summary section holds (`read_summary`)."""

    schemas: dict  # id -> mcap Schema
    channels: dict  # id -> mcap Channel
    statistics: Statistics | None


def read_summary(data, path: str, errors: list | None = None) -> Summary | None:
    """The schemas, channels and statistics of the summary section, if the file ends in a footer
    whose CRC over the summary matches; None otherwise (a damaged summary is reported in `errors`)."""
    end = len(data)
    foot = end - len(MAGIC) - 29
    if foot < len(MAGIC) or bytes(data[end - len(MAGIC):]) != MAGIC or data[foot] != Opcode.FOOTER \
            or _u64(data, foot + 1)[0] != 20:
        return None
    start, offsets_start, crc = struct.unpack_from("<QQI", data, foot + 9)
    if start == 0:
        return None  # no summary written
    scan = Scan(data, path, errors)
    if not len(MAGIC) <= start <= foot or not (offsets_start == 0 or start <= offsets_start <= foot):
        scan.err(foot, f"footer points to a summary at byte {start}, outside the file; not used", end, False)
        return None
    if crc and zlib.crc32(data[start:foot + 25]) != crc:
        scan.err(start, "summary CRC mismatch (damaged, or not where the footer says); not used", foot + 29,
                 False)
        return None
    summary = Summary({}, {}, None)
    sub = Scan(data, path, [])
    sub.data_end = True  # what follows is the summary section
    walk = sub._walk(data, start, offsets_start or foot, 0, top=True)
    while True:
        try:
            item = next(walk)
        except StopIteration as stop:
            problem = stop.value[1] if stop.value else (sub.errors[0].message if sub.errors else None)
            break
        record = item[2] if item[0] == RECORD else None
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, Statistics):
            summary.statistics = record
    if problem:  # a CRC that matches over a malformed summary: written so, not damaged; still unusable
        scan.err(start, f"summary section malformed ({problem}); not used", foot, False)
        return None
    return summary
