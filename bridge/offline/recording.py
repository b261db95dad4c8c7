"""Reading a recorded session: MCAP file(s) -> columnar numpy arrays per topic.

    session = load_session("logs/20261213T201500Z.mcap")            # or a list of rotated parts
    js = session.topics["/arm/joint_state"]
    js["log_time_ns"], js["publish_time_ns"]   # int64 ns
    js["position"]                            # float64 (n, 5), rad
    session.geometry.a, session.geometry.l   # m
    session.errors                           # what could not be read (truncated / corrupt parts)
    for t_ns, link, direction, raw in session.iter_raw(): ...   # raw MAVLink frames in log order

Files are walked by `armbridge.recorder.scan`, the scanner `armbridge recover` uses too: it reads forward,
skips a damaged chunk or byte range and resumes at the next whole record, takes schemas and channels
from the summary (when its CRC matches) as well as from the chunks, and bounds what a chunk may inflate
to (`max_chunk_bytes`). So a damaged file yields everything readable plus a `ReadError` per damaged place
(byte range, what was wrong); a missing file or one that is not MCAP at all raises `RecordingError`.
Messages are gathered with numpy (an hour at 1 kHz holds ~30 M records) and each JSON topic is decoded
with one `json.loads` over the joined messages.

Column rules: a JSON number field becomes int64 (all integers) or float64 (null -> NaN); bool -> bool;
string -> numpy unicode; a list of numbers -> a 2-D array (n, k); a nested object is flattened with dots
("memory.phi"); anything else (lists of objects, e.g. /tf) stays a numpy object array of Python values.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from itertools import chain
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from armbridge.topics import MAVLINK_ENCODING, MAVLINK_PREFIX, RAW_READ_ID_METADATA

from armbridge.recorder.scan import (
    CHUNK,
    MAGIC,  # noqa: F401 - re-exported: analyze and the bench check a file's magic with it
    MAX_CHUNK_BYTES,
    MESSAGE_HEADER,
    MESSAGES,
    MMAP_MIN_BYTES,
    RECORD,
    ReadError,
    Scan,
    Summary,
    map_file,
    not_mcap,
    read_summary,
)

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

class RecordingError(Exception):
    """A recording cannot be read at all (missing, not MCAP, unreadable). `path` names the file."""

    def __init__(self, path: str | Path, message: str):
        super().__init__(f"{path}: {message}")
        self.path = str(path)
        self.message = message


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
    #: MCAP sequence of each frame (int64); the link's read id when `read_ids` (the channel's metadata
    #: says so: topics.RAW_READ_ID_METADATA, recordings made through the link's tap), else a counter
    sequence: np.ndarray | None = None
    read_ids: bool = False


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

    def iter_raw(self, links: Iterable[str] | None = None, read_ids: bool = False) -> Iterator[tuple]:
        """Raw frames of every loaded /mavlink channel merged in log-time order (stable: file order on ties):
        (log_time_ns, link, direction, frame bytes), and with read_ids=True a fifth item, the frame's read
        id on its link (None in a recording made before the link's tap, see `RawChannel.read_ids`). For replay."""
        chans = [rc for rc in self.raw.values() if links is None or rc.link in set(links)]
        if not chans:
            return
        t = np.concatenate([rc.log_time_ns for rc in chans])
        which = np.concatenate([np.full(len(rc.log_time_ns), i) for i, rc in enumerate(chans)])
        idx = np.concatenate([np.arange(len(rc.log_time_ns)) for rc in chans])
        order = np.argsort(t, kind="stable")
        for o in order:
            rc = chans[which[o]]
            if read_ids:
                yield (int(t[o]), rc.link, rc.direction, rc.data[idx[o]],
                       int(rc.sequence[idx[o]]) if rc.read_ids and rc.sequence is not None else None)
            else:
                yield int(t[o]), rc.link, rc.direction, rc.data[idx[o]]


# ----------------------------------------------------------------------------------------------------
# What the reader keeps of a scan (armbridge.recorder.scan walks the file)


class _Acc:
    """Per-channel accumulation across buffers (chunks)."""

    __slots__ = ("log", "pub", "seq", "data")

    def __init__(self):
        self.log: list = []
        self.pub: list = []
        self.seq: list = []
        self.data: list = []


class _Collector:
    """Message columns, schemas, channels, metadata and attachments from the items of one file's scan."""

    def __init__(self, path: str, wanted, errors: list):
        self.path = path
        self.wanted = wanted  # callable(topic) -> bool
        self.errors = errors
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str, int, dict]] = {}  # id -> (topic, encoding, schema id, metadata)
        self.acc: dict[int, _Acc] = {}
        self.metadata: dict[str, dict] = {}
        self.attachments: dict[str, bytes] = {}
        self.header = ("", "")
        self.progress = None  # callable(bytes done)
        self.t_range: tuple[int, int] | None = None  # log_time range of every message, loaded or not
        self.unknown_acc: dict[int, _Acc] = {}  # messages of channels not (yet) defined
        self.counts: dict[int, int] = {}  # channel id -> messages seen, loaded or not
        self.deferred: list[tuple[int, int]] = []  # chunk spans for the parallel readers

    def known(self, summary: Summary | None) -> None:
        """Schemas and channels of the summary, so a damaged chunk that defined them orphans nothing."""
        if summary is not None:
            for r in summary.schemas.values():
                self.schemas[r.id] = (r.name, r.encoding, bytes(r.data))
            for r in summary.channels.values():
                self.channels[r.id] = (r.topic, r.message_encoding, r.schema_id, dict(r.metadata))

    def feed(self, scan: Scan, items) -> None:
        next_progress = 1 << 24
        for item in items:
            kind = item[0]
            if kind == MESSAGES:
                self._gather(scan, item[1], item[2], item[3])
            elif kind == RECORD:
                self._record(item[2])
            elif kind == CHUNK:
                if item[3]:
                    self.deferred.append((item[1], item[2]))
                if self.progress is not None and item[2] >= next_progress:
                    self.progress(item[2])
                    next_progress = item[2] + (1 << 24)

    def _record(self, r) -> None:
        if isinstance(r, Schema):
            self.schemas[r.id] = (r.name, r.encoding, bytes(r.data))
        elif isinstance(r, Channel):
            self.channels[r.id] = (r.topic, r.message_encoding, r.schema_id, dict(r.metadata))
        elif isinstance(r, Metadata):
            self.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Attachment):
            self.attachments[r.name] = bytes(r.data)
        elif isinstance(r, Header):
            self.header = (r.profile, r.library)

    def _gather(self, scan: Scan, buf, offsets: list, chunk: int | None) -> None:
        """Vectorised header decode of a run of message records, sorted into per-channel columns."""
        hdr, body = scan.message_table(buf, offsets, chunk)
        if not len(hdr):
            return
        cid = hdr["ch"]
        ends = body - MESSAGE_HEADER + hdr["len"].astype(np.int64)
        times = np.stack([hdr["log"].astype(np.int64), hdr["pub"].astype(np.int64)], axis=1)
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
            acc.seq.append(hdr["seq"][sel].astype(np.int64))
            acc.data.extend([buf[o:e] for o, e in zip(body[sel].tolist(), ends[sel].tolist())])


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
    return enc == MAVLINK_ENCODING or topic.startswith(MAVLINK_PREFIX)


def _piece(info: tuple, log_t: np.ndarray, pub_t: np.ndarray, seq: np.ndarray, datas: list, fields_by_topic,
           path: str, errors: list, pack_raw: bool = False):
    topic, enc = info[0], info[1]
    if _is_raw(topic, enc):
        if pack_raw:  # one bytes object + lengths pickles far faster than millions of small ones
            return ("raw", log_t, pub_t, (b"".join(datas), np.fromiter(map(len, datas), np.int64, len(datas))), seq)
        return ("raw", log_t, pub_t, datas, seq)
    if enc != "json":
        return ("other", log_t, pub_t, None)
    fields = fields_by_topic.get(topic) if fields_by_topic else None
    cols, ok = _decode(datas, topic, path, errors, fields)
    return ("cols", log_t[ok], pub_t[ok], cols)


def _acc_arrays(acc: _Acc) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log times, publish times, sequences) of a channel's messages."""
    if not acc.log:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(acc.log), np.concatenate(acc.pub), np.concatenate(acc.seq)


def _scan_group(path: str, spans: list, topics, fields_by_topic, channels: dict, schemas: dict,
                max_chunk_bytes: int):
    """Worker: read and decode a contiguous group of chunks of one file."""
    errors: list = []
    col = _Collector(path, _topic_filter(topics), errors)
    col.channels, col.schemas = dict(channels), dict(schemas)
    scan = Scan(b"", path, errors, max_chunk_bytes=max_chunk_bytes)
    with open(path, "rb") as fh:
        for off, end in spans:
            fh.seek(off)
            col.feed(scan, scan.chunk_items(fh.read(end - off), off))
    pieces = {cid: _piece(col.channels[cid], *_acc_arrays(acc), acc.data, fields_by_topic, path, errors, True)
              for cid, acc in col.acc.items()}
    unknown = {cid: (*_acc_arrays(acc), acc.data) for cid, acc in col.unknown_acc.items()}
    return pieces, unknown, col.channels, col.schemas, errors, col.t_range, col.counts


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
        data = map_file(path, MMAP_MIN_BYTES)
    except (OSError, ValueError) as err:
        raise RecordingError(path, f"cannot read: {getattr(err, 'strerror', None) or err}") from err
    why = not_mcap(data)
    if why:
        raise RecordingError(path, f"not an MCAP file ({why})")
    return data


MIN_CHUNKS_PER_JOB = 8


def load_session(path_or_paths, topics: Sequence[str] | None = None, progress: bool = False,
                 fields: dict | None = None, jobs: int = 1, max_chunk_bytes: int = MAX_CHUNK_BYTES) -> Session:
    """Load one session from an MCAP file or its rotated parts (concatenated in the order given).

    `topics`: topic names or fnmatch patterns to load (default all, raw /mavlink/* included).
    `fields`: {topic: [top-level field, ...]} to decode only those fields of a topic (faster; a listed
    field absent from the messages becomes a NaN column); other topics decode every field.
    `jobs`: processes reading the chunks of a large file in parallel (1 = this process only).
    `progress`: write a progress line to stderr while scanning large files.
    `max_chunk_bytes`: a chunk declaring more uncompressed bytes is skipped (reported), not inflated.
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
        summary = read_summary(data, spath, session.errors)
        errs_before = len(session.errors)
        sc = _Collector(spath, wanted, session.errors)
        sc.known(summary)
        scan = Scan(data, spath, session.errors, max_chunk_bytes=max_chunk_bytes, defer_chunks=jobs > 1)
        if progress and len(data) > (1 << 25):
            sc.progress = _Progress(spath, len(data))
        sc.feed(scan, scan.items())
        groups: list = []
        if sc.deferred and (scan.top_messages or len(sc.deferred) < 2 * MIN_CHUNKS_PER_JOB):
            # Small, or chunks mixed with top-level messages (order matters): read it here, in order.
            del session.errors[errs_before:]  # the first pass's findings are found again
            progress_line = sc.progress
            sc = _Collector(spath, wanted, session.errors)
            sc.known(summary)
            sc.progress = progress_line
            scan = Scan(data, spath, session.errors, max_chunk_bytes=max_chunk_bytes)
            sc.feed(scan, scan.items())
        elif sc.deferred:
            spans = _split(sc.deferred, min(jobs, max(1, len(sc.deferred) // MIN_CHUNKS_PER_JOB)))
            with ProcessPoolExecutor(max_workers=min(jobs, len(spans))) as ex:
                futs = [ex.submit(_scan_group, spath, g, topics, fields, sc.channels, sc.schemas,
                                  max_chunk_bytes) for g in spans]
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
        counts = dict(sc.counts)
        for g in groups:
            for c, k in g[6].items():
                counts[c] = counts.get(c, 0) + k
        for c, k in counts.items():
            topic = all_channels[c][0] if c in all_channels else f"<channel {c}>"
            session.message_counts[topic] = session.message_counts.get(topic, 0) + k
        # Messages seen before their channel (defined later in the file, or by a chunk another process
        # read): resolved now; those whose channel is defined nowhere readable are counted.
        unknown = 0
        unresolved = [(cid, (*_acc_arrays(acc), acc.data)) for cid, acc in sc.unknown_acc.items()]
        for pieces, unk, _c, _s, errs, t_range, _n in groups:
            session.errors.extend(errs)
            if t_range is not None:
                sc.t_range = t_range if sc.t_range is None else (min(sc.t_range[0], t_range[0]),
                                                                 max(sc.t_range[1], t_range[1]))
            file_pieces.extend(pieces.items())
            unresolved.extend(unk.items())
        for cid, (lt, pt, sq, datas) in unresolved:
            info = all_channels.get(cid)
            if info is None:
                unknown += len(lt)
            elif wanted(info[0]):
                file_pieces.append((cid, _piece(info, lt, pt, sq, datas, fields, spath, session.errors)))
        if not scan.data_end and not any(e.path == spath and e.data for e in session.errors[errs_before:]):
            session.errors.append(ReadError(spath, scan.readable_end, "truncated: the file ends before its "
                                            "data-end record (cut short, or still being written)", len(data)))
        if unknown:
            session.errors.append(ReadError(spath, -1, f"{unknown} message(s) on channels whose definition "
                                            "was lost (damaged chunk, no usable summary); skipped"))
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
        for cid, (topic, enc, sid, md) in all_channels.items():
            if wanted(topic) and topic not in session.channels:
                schema = all_schemas.get(sid)
                session.channels[topic] = {"message_encoding": enc, "schema_name": schema[0] if schema else "",
                                           "schema": schema[2] if schema else b"", "metadata": md}
        for cid, piece in file_pieces:
            per_topic.setdefault(all_channels[cid][0], []).append((piece, spath))
    for topic, info in session.channels.items():
        pieces = per_topic.get(topic, [])
        if _is_raw(topic, info["message_encoding"]):
            logs, pubs, seqs, datas = [], [], [], []
            for (_kind, lt, pt, payload, sq), _p in pieces:
                logs.append(lt), pubs.append(pt), seqs.append(sq)
                if isinstance(payload, tuple):
                    blob, lengths = payload
                    ends = np.cumsum(lengths).tolist()
                    datas.extend(blob[a:b] for a, b in zip([0] + ends[:-1], ends))
                else:
                    datas.extend(payload)
            bits = topic.strip("/").split("/")
            direction = bits[1] if len(bits) > 2 else ""
            link = "/".join(bits[2:]) if len(bits) > 2 else topic
            # read ids only when the channel says so (in the first file that defines it: a recording
            # made before the link's tap numbers its frames per topic instead)
            read_ids = all(info.get("metadata", {}).get(k) == v for k, v in RAW_READ_ID_METADATA.items())
            session.raw[topic] = RawChannel(topic, link, direction, _cat(logs), datas, _cat(pubs), _cat(seqs),
                                            read_ids)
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
