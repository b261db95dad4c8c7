"""Reading a recorded session: MCAP file(s) -> columnar numpy arrays per topic.

    session = load_session("logs/20261213T201500Z.mcap")            # or a list of rotated parts
    js = session.topics["/arm/joint_state"]
    js["log_time_ns"], js["publish_time_ns"]   # int64 ns
    js["position"]                            # float64 (n, 5), rad
    session.geometry.a, session.geometry.l   # m
    session.errors                           # what could not be read (truncated / corrupt parts)
    for t_ns, link, direction, raw in session.iter_raw(): ...   # raw MAVLink frames in log order

Why a private record scanner rather than mcap's reader: a one-hour 1 kHz session holds ~30 M records;
mcap's StreamReader builds a dataclass per record (several µs each), this scanner walks the records with
struct and gathers the message headers with numpy, then decodes each JSON topic with one `json.loads`
over the joined messages. It reads forward only (never the summary or the index), so a truncated or
corrupt file yields everything before the damage plus a `ReadError` saying where and what; a missing
file or one that is not MCAP at all raises `RecordingError` naming the path.

Column rules: a JSON number field becomes int64 (all integers) or float64 (null -> NaN); bool -> bool;
string -> numpy unicode; a list of numbers -> a 2-D array (n, k); a nested object is flattened with dots
("memory.phi"); anything else (lists of objects, e.g. /tf) stays a numpy object array of Python values.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import mmap
import os
import struct
import sys
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import chain
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np

try:  # msgspec decodes a field subset into structs, ~2x faster than orjson; optional
    import msgspec as _msgspec
except ImportError:  # pragma: no cover - depends on the environment
    _msgspec = None
try:  # orjson decodes ~2x faster than json; optional (the project works without it)
    import orjson as _fastjson

    _loads = _fastjson.loads
    _JSONError: tuple = (_fastjson.JSONDecodeError, ValueError)
except ImportError:  # pragma: no cover - depends on the environment
    _loads = json.loads
    _JSONError = (ValueError,)

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
# MCAP opcodes (https://mcap.dev/spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, OP_ATTACHMENT, OP_DATA_END = 0x0C, 0x09, 0x0F
_KNOWN_OPS = set(range(0x01, 0x10))
_MSG_HEADER = 22  # channel_id u16, sequence u32, log_time u64, publish_time u64
_HDR = np.dtype([("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")])

_u16 = struct.Struct("<H").unpack_from
_u32 = struct.Struct("<I").unpack_from
_u64 = struct.Struct("<Q").unpack_from


class RecordingError(Exception):
    """A recording cannot be read at all (missing, not MCAP, unreadable). `path` names the file."""

    def __init__(self, path: str | Path, message: str):
        super().__init__(f"{path}: {message}")
        self.path = str(path)
        self.message = message


@dataclass(frozen=True)
class ReadError:
    """Damage found while reading: the file, the byte offset of the record, what was wrong."""

    path: str
    offset: int
    message: str

    def __str__(self) -> str:
        return f"{self.path}: at byte {self.offset}: {self.message}"


@dataclass
class Geometry:
    """Arm geometry from the "geometry" metadata record: a, l in m; limits per joint name, rad."""

    a: float | None = None
    l: float | None = None
    limits: dict = field(default_factory=dict)


@dataclass
class RawChannel:
    """One raw MAVLink channel: frames as bytes with their times (int64 ns)."""

    topic: str
    link: str
    direction: str  # "rx" | "tx"
    log_time_ns: np.ndarray
    data: list
    publish_time_ns: np.ndarray | None = None


@dataclass
class Session:
    """A loaded session. `topics[topic]` maps column name -> numpy array (all the same length)."""

    paths: list
    topics: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)  # topic -> RawChannel
    metadata: dict = field(default_factory=dict)  # record name -> {key: str}
    attachments: dict = field(default_factory=dict)  # name -> bytes
    channels: dict = field(default_factory=dict)  # topic -> {"message_encoding", "schema_name", "schema"}
    errors: list = field(default_factory=list)  # ReadError
    profile: str = ""
    library: str = ""
    #: (first, last) log_time ns over every readable message of the file(s), loaded topics or not.
    file_time_range_ns: tuple | None = None
    #: Messages per topic in the file(s), loaded or not.
    message_counts: dict = field(default_factory=dict)

    @property
    def geometry(self) -> Geometry:
        g = self.metadata.get("geometry", {})
        try:
            a = float(g["a"]) if "a" in g else None
            l = float(g["l"]) if "l" in g else None
            limits = json.loads(g["limits"]) if g.get("limits") else {}
        except (ValueError, TypeError) as err:
            log.warning("bad geometry metadata %r: %s", g, err)
            return Geometry()
        return Geometry(a=a, l=l, limits=limits)

    @property
    def version(self) -> str | None:
        return self.metadata.get("armbridge", {}).get("version")

    @property
    def config_toml(self) -> str | None:
        text = self.metadata.get("armbridge", {}).get("config_toml")
        if text is None and "config.toml" in self.attachments:
            text = self.attachments["config.toml"].decode("utf-8", "replace")
        return text

    def count(self, topic: str) -> int:
        cols = self.topics.get(topic)
        if cols is not None:
            return len(cols["log_time_ns"])
        if topic in self.raw:
            return len(self.raw[topic].log_time_ns)
        return 0

    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        """(first, last) log_time over every readable message (loaded or not), or None if there is none."""
        if self.file_time_range_ns is not None:
            return self.file_time_range_ns
        lo, hi = [], []
        for cols in self.topics.values():
            t = cols["log_time_ns"]
            if len(t):
                lo.append(t.min()), hi.append(t.max())
        for rc in self.raw.values():
            if len(rc.log_time_ns):
                lo.append(rc.log_time_ns.min()), hi.append(rc.log_time_ns.max())
        return (int(min(lo)), int(max(hi))) if lo else None

    def iter_raw(self, links: Iterable[str] | None = None) -> Iterator[tuple[int, str, str, bytes]]:
        """Raw frames of every loaded /mavlink channel merged in log-time order (stable: file order on ties):
        (log_time_ns, link, direction, frame bytes). For replay."""
        chans = [rc for rc in self.raw.values() if links is None or rc.link in set(links)]
        if not chans:
            return
        t = np.concatenate([rc.log_time_ns for rc in chans])
        which = np.concatenate([np.full(len(rc.log_time_ns), i) for i, rc in enumerate(chans)])
        idx = np.concatenate([np.arange(len(rc.log_time_ns)) for rc in chans])
        order = np.argsort(t, kind="stable")
        for o in order:
            rc = chans[which[o]]
            yield int(t[o]), rc.link, rc.direction, rc.data[idx[o]]


# ----------------------------------------------------------------------------------------------------
# Record scanning


class _Acc:
    """Per-channel accumulation across buffers (chunks)."""

    __slots__ = ("log", "pub", "data")

    def __init__(self):
        self.log: list = []
        self.pub: list = []
        self.data: list = []


def _str(buf, pos: int) -> tuple[str, int]:
    n = _u32(buf, pos)[0]
    end = pos + 4 + n
    if end > len(buf):
        raise ValueError("string runs past the record")
    return bytes(buf[pos + 4:end]).decode("utf-8"), end


def _map(buf, pos: int) -> tuple[dict, int]:
    n = _u32(buf, pos)[0]
    end = pos + 4 + n
    pos += 4
    out = {}
    while pos < end:
        k, pos = _str(buf, pos)
        v, pos = _str(buf, pos)
        out[k] = v
    return out, end


class _Scanner:
    def __init__(self, path: str, wanted, errors: list):
        self.path = path
        self.wanted = wanted  # callable(topic) -> bool
        self.errors = errors
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str, int]] = {}  # id -> (topic, encoding, schema id)
        self.acc: dict[int, _Acc] = {}
        self.metadata: dict[str, dict] = {}
        self.attachments: dict[str, bytes] = {}
        self.header = ("", "")
        self.ended = False
        self.unknown_channel = 0
        self.progress = None  # callable(bytes done)
        self.t_range: tuple[int, int] | None = None  # log_time range of every message, loaded or not
        self.unknown_acc: dict[int, _Acc] = {}  # messages of channels not (yet) defined
        self.counts: dict[int, int] = {}  # channel id -> messages seen, loaded or not
        self.defer = False  # top-level chunks: record their spans instead of reading them (parallel load)
        self.deferred: list[tuple[int, int]] = []
        self.top_buf = None
        self.top_messages = 0

    def err(self, offset: int, message: str) -> None:
        e = ReadError(self.path, offset, message)
        log.warning("%s", e)
        self.errors.append(e)

    def scan(self, buf, pos: int, end: int, base: int, top: bool) -> None:
        """Walk records of buf[pos:end]; `base` is the file offset of buf[0] for error messages."""
        msg_off: list[int] = []  # start offsets of message records, decoded in bulk by _gather
        ap_off = msg_off.append
        next_progress = pos + (1 << 24)
        while pos < end:
            if pos + 9 > end:
                self.err(base + pos, f"truncated record header ({end - pos} of 9 bytes)")
                break
            op = buf[pos]
            if op == OP_MESSAGE and end == len(buf):
                # The hot path: a run of message records, one append each; checked after the run.
                try:
                    while buf[pos] == OP_MESSAGE:
                        nxt = pos + 9 + _u64(buf, pos + 1)[0]
                        ap_off(pos)
                        pos = nxt
                except IndexError:  # ran to the end of the buffer
                    pass
                except struct.error:
                    self.err(base + pos, f"truncated record header ({end - pos} of 9 bytes)")
                    break
                if pos > end:
                    bad = msg_off.pop()
                    self.err(base + bad, "truncated message record")
                    break
                if top and self.progress is not None and pos >= next_progress:
                    self.progress(pos)
                    next_progress = pos + (1 << 24)
                continue
            nxt = pos + 9 + _u64(buf, pos + 1)[0]
            if op == OP_MESSAGE:
                if nxt > end:
                    self.err(base + pos, "truncated message record")
                    break
                ap_off(pos)
                pos = nxt
                continue
            if op not in _KNOWN_OPS and op < 0x80:
                self.err(base + pos, f"invalid opcode 0x{op:02x} (corrupt data)")
                break
            if nxt > end:
                self.err(base + pos, f"truncated record (opcode 0x{op:02x}, needs {nxt - end} more bytes)")
                break
            try:
                self._record(op, buf, pos + 9, nxt, base, top, msg_off)
            except (ValueError, struct.error, UnicodeDecodeError) as err:
                self.err(base + pos, f"malformed record (opcode 0x{op:02x}): {err}")
            pos = nxt
            if self.ended:
                break
            if top and self.progress is not None and pos >= next_progress:
                self.progress(pos)
                next_progress = pos + (1 << 24)
        self._gather(buf, msg_off, base)

    def _record(self, op, buf, body, nxt, base, top, msg_off) -> None:
        if op == OP_CHUNK and top and self.defer:
            self.deferred.append((base + body - 9, base + nxt))
        elif op == OP_CHUNK:
            # Flush messages seen so far so channel records inside the chunk keep their order.
            self._gather(buf, msg_off, base)
            msg_off.clear()
            self._chunk(buf, body, nxt, base)
        elif op == OP_SCHEMA:
            sid = _u16(buf, body)[0]
            name, p = _str(buf, body + 2)
            enc, p = _str(buf, p)
            n = _u32(buf, p)[0]
            self.schemas[sid] = (name, enc, bytes(buf[p + 4:p + 4 + n]))
        elif op == OP_CHANNEL:
            self._gather(buf, msg_off, base)
            msg_off.clear()
            cid, sid = struct.unpack_from("<HH", buf, body)
            topic, p = _str(buf, body + 4)
            enc, p = _str(buf, p)
            self.channels[cid] = (topic, enc, sid)
        elif op == OP_METADATA:
            name, p = _str(buf, body)
            self.metadata[name], _ = _map(buf, p)
        elif op == OP_ATTACHMENT:
            p = body + 16
            name, p = _str(buf, p)
            _media, p = _str(buf, p)
            n = _u64(buf, p)[0]
            self.attachments[name] = bytes(buf[p + 8:p + 8 + n])
        elif op == OP_HEADER:
            profile, p = _str(buf, body)
            library, _ = _str(buf, p)
            self.header = (profile, library)
        elif op in (OP_DATA_END, OP_FOOTER) and top:
            self.ended = True

    def _chunk(self, buf, body, nxt, base) -> None:
        _start, _end, usize, ucrc = struct.unpack_from("<QQQI", buf, body)
        comp, p = _str(buf, body + 28)
        n = _u64(buf, p)[0]
        data = buf[p + 8:p + 8 + n]
        if p + 8 + n > nxt:
            raise ValueError("chunk records run past the chunk")
        try:
            if comp == "":
                inner = bytes(data)
            elif comp == "zstd":
                import zstandard
                inner = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=usize)
            elif comp == "lz4":
                import lz4.frame
                inner = lz4.frame.decompress(bytes(data))
            else:
                raise ValueError(f"unknown chunk compression {comp!r}")
        except Exception as err:  # zstd/lz4 raise their own types; the chunk is lost either way
            self.err(base + body - 9, f"chunk cannot be decompressed ({comp}): {err}; its messages are skipped")
            return
        if len(inner) != usize:
            self.err(base + body - 9, f"chunk decompressed to {len(inner)} bytes, expected {usize}; skipped")
            return
        if ucrc and zlib.crc32(inner) != ucrc:
            self.err(base + body - 9, "chunk CRC mismatch (corrupt data); its messages are skipped")
            return
        self.scan(inner, 0, len(inner), base + body - 9, top=False)

    def _gather(self, buf, msg_off: list, base: int) -> None:
        """Vectorised header decode of the message records found in one buffer."""
        if not msg_off:
            return
        if buf is self.top_buf:
            self.top_messages += len(msg_off)
        off = np.asarray(msg_off, dtype=np.int64)
        arr = np.frombuffer(buf, dtype=np.uint8)
        idx = off[:, None] + np.arange(1, 9 + _MSG_HEADER)
        if idx[-1, -1] >= len(arr):  # a too-short last record: its header is garbage, caught below
            idx = np.minimum(idx, len(arr) - 1)
        hdr = np.ascontiguousarray(arr[idx]).view(_HDR).reshape(-1)
        length = hdr["len"].astype(np.int64)
        short = length < _MSG_HEADER
        if short.any():
            self.err(base + int(off[short][0]), f"{int(short.sum())} message record(s) shorter than a message "
                                                "header (corrupt data); skipped")
            keep = ~short
            off, hdr, length = off[keep], hdr[keep], length[keep]
            if not len(off):
                return
        cid = hdr["ch"]
        ends = off + 9 + length
        times = np.stack([hdr["log"].astype(np.int64), hdr["pub"].astype(np.int64)], axis=1)
        off = off + 9  # message body
        msg_end = ends
        lo, hi = int(times[:, 0].min()), int(times[:, 0].max())
        self.t_range = (min(self.t_range[0], lo), max(self.t_range[1], hi)) if self.t_range else (lo, hi)
        chans, counts = np.unique(cid, return_counts=True)
        for c, k in zip(chans.tolist(), counts.tolist()):
            self.counts[c] = self.counts.get(c, 0) + k
        for c in chans.tolist():
            info = self.channels.get(c)
            sel = np.nonzero(cid == c)[0]
            if info is None:
                acc = self.unknown_acc.get(c)
                if acc is None:
                    acc = self.unknown_acc[c] = _Acc()
            elif not self.wanted(info[0]):
                continue
            else:
                acc = self.acc.get(c)
                if acc is None:
                    acc = self.acc[c] = _Acc()
            acc.log.append(times[sel, 0])
            acc.pub.append(times[sel, 1])
            acc.data.extend([buf[o + _MSG_HEADER:e] for o, e in zip(off[sel].tolist(),
                                                                   np.asarray(msg_end)[sel].tolist())])


# ----------------------------------------------------------------------------------------------------
# JSON -> columns


def _loads_each(datas: list, topic: str, path: str, errors: list) -> tuple[list, np.ndarray]:
    """Decode one by one and drop (and report) the messages that are not JSON objects."""
    out, ok = [], np.ones(len(datas), dtype=bool)
    for i, d in enumerate(datas):
        try:
            obj = _loads(d)
            if type(obj) is not dict:
                raise ValueError("not a JSON object")
            out.append(obj)
        except _JSONError:
            ok[i] = False
    e = ReadError(path, -1, f"{topic}: {int((~ok).sum())} message(s) are not valid JSON objects; skipped")
    log.warning("%s", e)
    errors.append(e)
    return out, ok


_SUBSET_DECODERS: dict = {}


def _subset_decoder(fields: tuple):
    dec = _SUBSET_DECODERS.get(fields)
    if dec is None:
        # Attribute names f0, f1, ... renamed to the JSON keys: any key works, keywords included.
        st = _msgspec.defstruct("Subset", [(f"f{i}", Any, None) for i in range(len(fields))],
                                rename={f"f{i}": f for i, f in enumerate(fields)})
        dec = _SUBSET_DECODERS[fields] = _msgspec.json.Decoder(list[st])
    return dec


def _decode(datas: list, topic: str, path: str, errors: list, fields) -> tuple[dict, np.ndarray]:
    """Columns of one topic's messages (all fields, or only `fields`), and the mask of messages kept."""
    if not datas:
        return {}, np.ones(0, dtype=bool)
    blob = b"[" + b",".join(datas) + b"]"
    if fields is not None and _msgspec is not None:
        fields = tuple(fields)
        try:
            objs = _subset_decoder(fields).decode(blob)
            if len(objs) == len(datas):
                out: dict = {}
                for i, f in enumerate(fields):
                    _add_column(out, f, list(map(attrgetter(f"f{i}"), objs)))
                return out, np.ones(len(datas), dtype=bool)
        except (_msgspec.DecodeError, ValueError):
            pass
    try:
        msgs = _loads(blob)
        ok = np.ones(len(datas), dtype=bool)
        if len(msgs) != len(datas) or not all(type(m) is dict for m in msgs):
            raise ValueError("not one JSON object per message")
    except _JSONError:
        msgs, ok = _loads_each(datas, topic, path, errors)
    if not msgs:
        return {}, ok
    if fields is not None:
        out = {}
        for f in fields:
            _add_column(out, f, [m.get(f) for m in msgs])
        return out, ok
    return _columns(msgs), ok


def _column(values: list) -> np.ndarray:
    first = next((v for v in values if v is not None), None)
    if first is None:
        return np.full(len(values), np.nan)
    try:
        if isinstance(first, (bool, int, float, str)):
            arr = np.array(values)
            kind = arr.dtype.kind
            if isinstance(first, bool):
                if kind == "b":
                    return arr
            elif isinstance(first, str):
                if kind == "U" and all(type(v) is str for v in values):  # numpy would stringify others
                    return arr
            elif kind == "f":
                return arr
            elif kind in "iu":
                return arr.astype(np.int64)
            elif kind == "O":
                return np.array(values, dtype=np.float64)  # numbers with nulls -> NaN
        elif isinstance(first, list) and all(isinstance(x, (int, float)) or x is None for x in first):
            if any(type(x) is float for x in first) and first is values[0]:
                lengths = set(map(len, values)) if all(type(v) is list for v in values) else None
                if lengths is not None and len(lengths) == 1:
                    k = lengths.pop()
                    try:  # twice as fast as np.array on a list of lists; None raises -> the slow path
                        return np.fromiter(chain.from_iterable(values), np.float64,
                                           count=k * len(values)).reshape(len(values), k)
                    except TypeError:
                        pass
            arr = np.array(values)
            if arr.ndim == 2 and arr.dtype.kind in "iuf":
                return arr if arr.dtype.kind == "f" else arr.astype(np.int64)
            arr = np.array(values, dtype=np.float64)
            if arr.ndim == 2:
                return arr
    except (ValueError, TypeError, OverflowError):
        pass
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def _add_column(out: dict, name: str, vals: list) -> None:
    first = next((v for v in vals if v is not None), None)
    if isinstance(first, dict):
        out.update(_columns([v if isinstance(v, dict) else {} for v in vals], name + "."))
    else:
        out[name] = _column(vals)


def _columns(msgs: list, prefix: str = "") -> dict[str, np.ndarray]:
    k0 = msgs[0].keys()
    uniform = all(m.keys() == k0 for m in msgs)
    keys = dict.fromkeys(k0)
    if not uniform:
        for m in msgs:
            keys.update(dict.fromkeys(m))
    out: dict[str, np.ndarray] = {}
    for k in keys:
        _add_column(out, prefix + k, list(map(itemgetter(k), msgs)) if uniform else [m.get(k) for m in msgs])
    return out


def _concat_columns(pieces: list[dict]) -> dict[str, np.ndarray]:
    """Concatenate column dicts (pieces of one topic); a column missing from a piece is NaN / None there."""
    pieces = [p for p in pieces if len(p["log_time_ns"])] or pieces[:1]
    if len(pieces) == 1:
        return pieces[0]
    names = list(dict.fromkeys(k for p in pieces for k in p))
    out = {}
    for k in names:
        parts = []
        for p in pieces:
            n = len(p["log_time_ns"])
            if k in p:
                parts.append(p[k])
            else:
                ref = next(q[k] for q in pieces if k in q)
                fill = np.empty((n,) + ref.shape[1:], dtype=object if ref.dtype.kind in "OU" else np.float64)
                fill[...] = None if fill.dtype.kind == "O" else np.nan
                parts.append(fill)
        try:
            out[k] = np.concatenate(parts)
        except (ValueError, TypeError):
            out[k] = np.concatenate([np.asarray(x, dtype=object) for x in parts])
    return out


# ----------------------------------------------------------------------------------------------------
# Pieces: one channel's messages from one part of a file, decoded


def _is_raw(topic: str, enc: str) -> bool:
    return enc == "mavlink" or topic.startswith("/mavlink/")


def _piece(info: tuple, log_t: np.ndarray, pub_t: np.ndarray, datas: list, fields_by_topic, path: str,
           errors: list, pack_raw: bool = False):
    topic, enc, _sid = info
    if _is_raw(topic, enc):
        if pack_raw:  # one bytes object + lengths pickles far faster than millions of small ones
            return ("raw", log_t, pub_t, (b"".join(datas), np.fromiter(map(len, datas), np.int64, len(datas))))
        return ("raw", log_t, pub_t, datas)
    if enc != "json":
        return ("other", log_t, pub_t, None)
    fields = fields_by_topic.get(topic) if fields_by_topic else None
    cols, ok = _decode(datas, topic, path, errors, fields)
    return ("cols", log_t[ok], pub_t[ok], cols)


def _acc_arrays(acc: _Acc) -> tuple[np.ndarray, np.ndarray]:
    if not acc.log:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(acc.log), np.concatenate(acc.pub)


def _scan_group(path: str, spans: list, topics, fields_by_topic, channels: dict, schemas: dict):
    """Worker: read and decode a contiguous group of chunks of one file."""
    errors: list = []
    sc = _Scanner(path, _topic_filter(topics), errors)
    sc.channels, sc.schemas = dict(channels), dict(schemas)
    with open(path, "rb") as fh:
        for off, end in spans:
            fh.seek(off)
            buf = fh.read(end - off)
            try:
                sc._chunk(buf, 9, len(buf), off)
            except (ValueError, struct.error, UnicodeDecodeError) as err:
                sc.err(off, f"malformed chunk record: {err}")
    pieces = {cid: _piece(sc.channels[cid], *_acc_arrays(acc), acc.data, fields_by_topic, path, errors, True)
              for cid, acc in sc.acc.items()}
    unknown = {cid: (*_acc_arrays(acc), acc.data) for cid, acc in sc.unknown_acc.items()}
    return pieces, unknown, sc.channels, sc.schemas, errors, sc.t_range, sc.counts


def _summary_channels(data: bytes, path: str) -> tuple[dict, dict]:
    """Schemas and channels from the summary section, when the file is complete (they may otherwise be
    defined inside chunks, where a parallel reader of later chunks cannot see them)."""
    foot = len(data) - len(MAGIC) - 29
    if foot < len(MAGIC) or data[-len(MAGIC):] != MAGIC or data[foot] != OP_FOOTER:
        return {}, {}
    start = _u64(data, foot + 9)[0]
    if not (len(MAGIC) <= start < foot):
        return {}, {}
    sc = _Scanner(path, lambda t: False, [])
    sc.scan(data, start, foot, 0, top=False)
    return sc.channels, sc.schemas


def _split(spans: list, n: int) -> list[list]:
    """n contiguous groups of about equal bytes."""
    sizes = np.array([e - o for o, e in spans], dtype=np.float64)
    edges = np.searchsorted(np.cumsum(sizes), np.linspace(0, sizes.sum(), n + 1)[1:-1])
    groups, last = [], 0
    for e in list(edges) + [len(spans)]:
        e = int(max(e, last))
        if e > last:
            groups.append(spans[last:e])
        last = e
    return groups


# ----------------------------------------------------------------------------------------------------


def _topic_filter(topics: Sequence[str] | None):
    if topics is None:
        return lambda t: True
    pats = list(topics)
    return lambda t: any(fnmatch.fnmatchcase(t, p) for p in pats)


def _open(path: Path):
    if not path.exists():
        raise RecordingError(path, "no such file")
    if not path.is_file():
        raise RecordingError(path, "not a regular file")
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            # Map large files: the reader touches only the records it needs (chunk headers in parallel
            # mode), and an hour-long file need not be copied into memory.
            data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size > MMAP_MIN_BYTES else fh.read()
    except (OSError, ValueError) as err:
        raise RecordingError(path, f"cannot read: {getattr(err, 'strerror', None) or err}") from err
    if len(data) < len(MAGIC) or data[:len(MAGIC)] != MAGIC:
        what = "empty file" if not data else "does not start with the MCAP magic"
        raise RecordingError(path, f"not an MCAP file ({what})")
    return data


MIN_CHUNKS_PER_JOB = 8
MMAP_MIN_BYTES = 64 << 20


def load_session(path_or_paths, topics: Sequence[str] | None = None, progress: bool = False,
                 fields: dict | None = None, jobs: int = 1) -> Session:
    """Load one session from an MCAP file or its rotated parts (concatenated in the order given).

    `topics`: topic names or fnmatch patterns to load (default all, raw /mavlink/* included).
    `fields`: {topic: [top-level field, ...]} to decode only those fields of a topic (faster; a listed
    field absent from the messages becomes a NaN column); other topics decode every field.
    `jobs`: processes reading the chunks of a large file in parallel (1 = this process only).
    `progress`: write a progress line to stderr while scanning large files.
    Raises RecordingError for a missing / non-MCAP file; damage inside a file becomes `session.errors`.
    """
    paths = [Path(path_or_paths)] if isinstance(path_or_paths, (str, Path)) else [Path(p) for p in path_or_paths]
    if not paths:
        raise RecordingError("", "no recording given")
    wanted = _topic_filter(topics)
    session = Session(paths=[str(p) for p in paths])
    per_topic: dict[str, list] = {}  # topic -> [piece, ...] in file order
    for path in paths:
        data = _open(path)
        spath = str(path)
        errs_before = len(session.errors)
        sc = _Scanner(spath, wanted, session.errors)
        sc.top_buf = data
        sc.defer = jobs > 1
        if progress and len(data) > (1 << 25):
            sc.progress = _Progress(spath, len(data))
        sc.scan(data, len(MAGIC), len(data), 0, top=True)
        groups: list = []
        if sc.deferred and (sc.top_messages or len(sc.deferred) < 2 * MIN_CHUNKS_PER_JOB):
            # Small, or chunks mixed with top-level messages (order matters): read it here, in order.
            del session.errors[errs_before:]  # the first pass's findings are found again
            sc = _Scanner(spath, wanted, session.errors)
            sc.top_buf = data
            sc.scan(data, len(MAGIC), len(data), 0, top=True)
        elif sc.deferred:
            chans, schemas = _summary_channels(data, spath)
            chans.update(sc.channels)
            schemas.update(sc.schemas)
            spans = _split(sc.deferred, min(jobs, max(1, len(sc.deferred) // MIN_CHUNKS_PER_JOB)))
            with ProcessPoolExecutor(max_workers=min(jobs, len(spans))) as ex:
                futs = [ex.submit(_scan_group, spath, g, topics, fields, chans, schemas) for g in spans]
                for k, fut in enumerate(futs):
                    groups.append(fut.result())
                    if sc.progress is not None:
                        sc.progress(spans[k][-1][1])
        if sc.progress is not None:
            sc.progress.done()
        # Merge what this file told us: channels from every part, then pieces in file order.
        all_channels = dict(sc.channels)
        all_schemas = dict(sc.schemas)
        for g in groups:
            all_channels.update(g[2])
            all_schemas.update(g[3])
        file_pieces: list[tuple[int, tuple]] = []
        for cid, acc in sc.acc.items():
            file_pieces.append((cid, _piece(sc.channels[cid], *_acc_arrays(acc), acc.data, fields, spath,
                                            session.errors)))
        unknown = 0
        for cid, acc in sc.unknown_acc.items():
            unknown += sum(len(x) for x in acc.log)
        counts = dict(sc.counts)
        for g in groups:
            for c, k in g[6].items():
                counts[c] = counts.get(c, 0) + k
        for c, k in counts.items():
            topic = all_channels[c][0] if c in all_channels else f"<channel {c}>"
            session.message_counts[topic] = session.message_counts.get(topic, 0) + k
        for pieces, unk, _c, _s, errs, t_range, _n in groups:
            session.errors.extend(errs)
            if t_range is not None:
                sc.t_range = t_range if sc.t_range is None else (min(sc.t_range[0], t_range[0]),
                                                                 max(sc.t_range[1], t_range[1]))
            file_pieces.extend(pieces.items())
            for cid, (lt, pt, datas) in unk.items():
                info = all_channels.get(cid)
                if info is None:
                    unknown += len(lt)
                elif wanted(info[0]):
                    file_pieces.append((cid, _piece(info, lt, pt, datas, fields, spath, session.errors)))
        if not sc.ended and not any(e.path == spath for e in session.errors):
            session.errors.append(ReadError(spath, len(data), "file ends before the data-end record "
                                            "(truncated or still being written)"))
        if unknown:
            session.errors.append(ReadError(spath, -1, f"{unknown} message(s) on unknown channels"))
        if sc.t_range is not None:
            r = session.file_time_range_ns
            session.file_time_range_ns = sc.t_range if r is None else (min(r[0], sc.t_range[0]),
                                                                       max(r[1], sc.t_range[1]))
        if not session.library:
            session.profile, session.library = sc.header
        for name, md in sc.metadata.items():
            session.metadata.setdefault(name, md)
        for name, att in sc.attachments.items():
            session.attachments.setdefault(name, att)
        for cid, (topic, enc, sid) in all_channels.items():
            if wanted(topic) and topic not in session.channels:
                schema = all_schemas.get(sid)
                session.channels[topic] = {"message_encoding": enc, "schema_name": schema[0] if schema else "",
                                           "schema": schema[2] if schema else b""}
        for cid, piece in file_pieces:
            per_topic.setdefault(all_channels[cid][0], []).append((piece, spath))
    for topic, info in session.channels.items():
        pieces = per_topic.get(topic, [])
        if _is_raw(topic, info["message_encoding"]):
            logs, pubs, datas = [], [], []
            for (_kind, lt, pt, payload), _p in pieces:
                logs.append(lt), pubs.append(pt)
                if isinstance(payload, tuple):
                    blob, lengths = payload
                    ends = np.cumsum(lengths).tolist()
                    datas.extend(blob[a:b] for a, b in zip([0] + ends[:-1], ends))
                else:
                    datas.extend(payload)
            bits = topic.strip("/").split("/")
            direction = bits[1] if len(bits) > 2 else ""
            link = "/".join(bits[2:]) if len(bits) > 2 else topic
            session.raw[topic] = RawChannel(topic, link, direction, _cat(logs), datas, _cat(pubs))
            continue
        if info["message_encoding"] != "json":
            session.errors.append(ReadError(pieces[0][1] if pieces else "", -1,
                                            f"{topic}: message encoding {info['message_encoding']!r} not decoded"))
            continue
        cols_list = [{"log_time_ns": lt, "publish_time_ns": pt, **cols} for (_k, lt, pt, cols), _p in pieces]
        session.topics[topic] = _concat_columns(cols_list) if cols_list else {
            "log_time_ns": np.zeros(0, np.int64), "publish_time_ns": np.zeros(0, np.int64)}
    return session


def _cat(arrays: list) -> np.ndarray:
    return np.concatenate(arrays) if arrays else np.zeros(0, np.int64)


class _Progress:
    """A small stderr progress line (tqdm is not a dependency)."""

    def __init__(self, name: str, total: int):
        self.name, self.total = name, total

    def __call__(self, done: int) -> None:
        pct = 100.0 * done / self.total
        sys.stderr.write(f"\r{self.name}: reading {pct:5.1f}% ({done >> 20} of {self.total >> 20} MiB)")
        sys.stderr.flush()

    def done(self) -> None:
        sys.stderr.write(f"\r{self.name}: read {self.total >> 20} MiB" + " " * 20 + "\n")
        sys.stderr.flush()
