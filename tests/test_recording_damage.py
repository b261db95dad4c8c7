"""Damaged recordings: real files, damaged on purpose, recovered by real `armbridge recover --in-place`
processes and read by `armbridge analyze` / `load_session`.

Two real sources: the daemon's recorder (`ProcessRecorder`, the writer `run` and `demo` use) and mcap's
Writer (tests/session_factory.py, the synthetic 1 kHz session). Each is damaged in every kind of record
(header, schema, channel, chunk header fields, compressed body, message index, statistics, chunk index,
summary offsets, footer), cut at many offsets, zero-filled over ranges, given a duplicated chunk and a
zip-bomb chunk. For each, from the reference reader (`mcap.reader.make_reader`, CRCs checked):
- the in-place result is a valid MCAP, holding no message the original did not hold, none twice, and
  every message of every chunk the damage did not touch (counted against the undamaged original);
- the original bytes still exist after --in-place (`<stem>.original.mcap`);
- the exit status says what happened: 0 nothing lost, 3 something lost or the file cut short (1 when
  nothing was readable, with one clear line);
- `load_session` (behind analyze) reads the damaged file the same way: the same messages survive.
"""

from __future__ import annotations

import io
import json
import os
import random
import subprocess
import sys
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

import armbridge
from armbridge import topics
from armbridge.recorder import ProcessRecorder, RecorderConfig
from armbridge.offline.recording import load_session
from session_factory import SessionSpec, write_session

REPO = Path(armbridge.__file__).resolve().parents[1]  # the tree under test, even from a copy of this file
MiB = 1 << 20


# -- the originals ---------------------------------------------------------------------------------

@dataclass
class Span:
    kind: str  # record kind: "header", "chunk", "message_index", "schema", ...
    offset: int
    length: int  # whole record, opcode and length field included

    @property
    def end(self) -> int:
        return self.offset + self.length


@dataclass
class Original:
    path: Path
    data: bytes
    messages: list  # (topic, log_time, publish_time, sequence, data) in file order
    chunks: list  # (Span, [message tuples]) in file order
    spans: list  # every top-level record
    summary_start: int

    def first(self, kind: str, nth: int = 0) -> Span:
        return [s for s in self.spans if s.kind == kind][nth]

    def survivors_if(self, damaged: range) -> Counter:
        """The messages of every chunk the damaged byte range does not touch."""
        keep: Counter = Counter()
        for span, msgs in self.chunks:
            if span.end <= damaged.start or span.offset >= damaged.stop:
                keep.update(msgs)
        return keep


_KINDS = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
          0x07: "message_index", 0x08: "chunk_index", 0x09: "attachment", 0x0A: "attachment_index",
          0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata_index", 0x0E: "summary_offset",
          0x0F: "data_end"}


def _describe(path: Path) -> Original:
    data = path.read_bytes()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        channels = reader.get_summary().channels
        messages = [_key(c.topic, m) for _, c, m in reader.iter_messages(log_time_order=False)]
    spans, pos = [], 8
    while pos < len(data) - 8:  # an intact file: record lengths are all true
        length = 9 + int.from_bytes(data[pos + 1:pos + 9], "little")
        spans.append(Span(_KINDS[data[pos]], pos, length))
        pos += length
    chunks = []
    for span in (s for s in spans if s.kind == "chunk"):
        chunk = next(iter(StreamReader(io.BytesIO(data[span.offset:span.end]), skip_magic=True,
                                       emit_chunks=True).records))
        recs = breakup_chunk(chunk, validate_crc=True)
        chunks.append((span, [_key(channels[r.channel_id].topic, r) for r in recs if isinstance(r, Message)]))
    assert sum(len(m) for _, m in chunks) == len(messages) and len(chunks) >= 6
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], "little")
    return Original(path, data, messages, chunks, spans, summary_start)


def _key(topic: str, m: Message) -> tuple:
    return topic, m.log_time, m.publish_time, m.sequence, bytes(m.data)


def _recorder_file(d: Path) -> Path:
    """A real recording by the daemon's recorder process: raw frames and a JSON topic, metadata and an
    attachment, ~20 chunks (channels are defined in the first chunk only, as the recorder does)."""
    rec = ProcessRecorder(RecorderConfig(out_dir=d, prefix="rec", chunk_bytes=6000, min_free_bytes=0),
                          {"armbridge": {"version": "test", "config_toml": "x = 1\n"}},
                          {"config.toml": ("application/toml", b"x = 1\n")}).start()
    for i in range(3000):
        rec.write_raw("arm", "rx", b"\xfd\x09" + i.to_bytes(4, "little") + bytes(i % 13), 1000 * i)
        if i % 3 == 0:
            rec.write(topics.BRIDGE_TIMING, 1000 * i + 1, {"state_seq": i, "rx_ns": i, "tx_ns": i + 5,
                                                           "latency_ns": 5, "late": False})
    rec.close()
    assert rec.error is None
    return rec.paths[0]


def _writer_file(d: Path) -> Path:
    path = d / "writer.mcap"
    write_session(path, SessionSpec(idle=50, seg=(200, 150, 100, 150, 150), fault_ticks=100, late_ticks=(60,),
                                    limited={"joint_velocity": (100, 120)}), chunk_size=24 * 1024)
    return path


# the damage matrix on the recorder's own files in the default run; on the reference writer's files too
# in the slow run (.ci/run runs both)
@pytest.fixture(scope="module", params=["recorder", pytest.param("mcap-writer", marks=pytest.mark.slow)])
def original(request, tmp_path_factory) -> Original:
    d = tmp_path_factory.mktemp(request.param)
    return _describe(_recorder_file(d) if request.param == "recorder" else _writer_file(d))


# -- running recover as a user does ------------------------------------------------------------------

def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "armbridge.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=dict(os.environ, PYTHONPATH=str(REPO)))


def _read_back(path: Path) -> list:
    """The messages of a file by the reference reader, which must accept it (summary, CRCs)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        got = [_key(c.topic, m) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert summary.statistics.message_count == len(got)
    return got


def _recover_in_place(orig: Original, damaged: bytes, tmp_path: Path, expect_lost: bool | None = None,
                      must_keep: Counter | None = None) -> list:
    """Write `damaged`, run `armbridge recover --in-place` on it and check the rules of this file's
    docstring; returns the recovered messages."""
    path = tmp_path / "damaged.mcap"
    path.write_bytes(damaged)
    res = _cli("recover", "--in-place", str(path), cwd=tmp_path)
    assert "Traceback" not in res.stderr, res.stderr
    got = _read_back(path)
    have, whole = Counter(got), Counter(orig.messages)
    assert not have - whole, "recover invented messages"
    assert max(have.values(), default=1) == 1, "a message appears twice"
    missing = (whole if must_keep is None else must_keep) - have
    assert not missing, f"{sum(missing.values())} messages of undamaged chunks lost\n{res.stdout}"
    lost = len(got) < len(orig.messages) if expect_lost is None else expect_lost
    assert res.returncode == (3 if lost else 0), res.stdout + res.stderr
    assert f"recovered {len(got)} messages" in res.stdout
    assert (tmp_path / "damaged.original.mcap").read_bytes() == damaged, "the original bytes are gone"
    return got


def _flip(data: bytes, at: int, bit: int = 0) -> bytes:
    b = bytearray(data)
    b[at] ^= 1 << bit
    return bytes(b)


# -- a flipped bit in every kind of record -----------------------------------------------------------

def _chunk_field_offsets(orig: Original, span: Span) -> dict[str, int]:
    body = span.offset + 9
    clen = int.from_bytes(orig.data[body + 28:body + 32], "little")
    return {"opcode": span.offset, "record length": span.offset + 1, "message start time": body,
            "uncompressed size": body + 16, "uncompressed crc": body + 24, "compression length": body + 28,
            "compressed size": body + 32 + clen, "compressed body": body + 40 + clen + 7}


@pytest.mark.parametrize("nth", [0, 3])
@pytest.mark.parametrize("field", ["opcode", "record length", "message start time", "uncompressed size",
                                   "uncompressed crc", "compression length", "compressed size",
                                   "compressed body"])
def test_flipped_bit_in_a_chunk_loses_that_chunk_only(original, tmp_path, nth, field):
    """A bit flipped in a chunk's header or body costs that chunk's messages at most (a flip in a time
    field is not even damage: every message survives). The first chunk defines every channel: its loss
    orphans nothing, the summary defines them too."""
    span = [s for s, _ in original.chunks][nth]
    at = _chunk_field_offsets(original, span)[field]
    _recover_in_place(original, _flip(original.data, at, 3), tmp_path,
                      must_keep=original.survivors_if(range(span.offset, span.end)))


@pytest.mark.parametrize("kind,where", [
    ("header", "opcode"), ("header", "length"), ("header", "body"),
    ("message_index", "opcode"), ("message_index", "length"), ("message_index", "body"),
    ("metadata", "length"),
    ("data_end", "body"),
    ("schema", "body"), ("channel", "body"), ("channel", "length"),  # in the summary section
    ("statistics", "body"), ("chunk_index", "body"), ("chunk_index", "length"), ("summary_offset", "body"),
    ("footer", "opcode"), ("footer", "body"), ("footer", "crc"),
])
def test_flipped_bit_outside_chunks_loses_no_message(original, tmp_path, kind, where):
    """A bit flipped in the header, a message index, a metadata record's length, the data end, any
    summary record (schema, channel, statistics, chunk index, summary offset) or the footer: every
    message survives and the exit status is 0 (indexes and summary are rebuilt) -- except a metadata
    record lost to its damaged length, which is 3."""
    nth = 0 if kind not in ("message_index", "chunk_index") else 2
    span = original.first(kind, nth)
    at = {"opcode": span.offset, "length": span.offset + 1, "body": span.offset + span.length // 2,
          "crc": span.end - 1}[where]
    damaged = _flip(original.data, at, 5 if where == "length" else 1)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(damaged)
    with open(original.path, "rb") as fh:
        meta = sum(1 for _ in make_reader(fh).iter_metadata())
    got = _recover_in_place(original, damaged, tmp_path, expect_lost=None if kind != "metadata" else True)
    assert len(got) == len(original.messages)
    with open(path, "rb") as fh:
        kept_meta = sum(1 for _ in make_reader(fh).iter_metadata())
    assert kept_meta == meta - (kind == "metadata")


# -- truncation, zeroed ranges, a duplicated chunk ------------------------------------------------------

def test_truncation_at_many_offsets(original, tmp_path):
    """Cut inside and between every kind of record: every chunk wholly before the cut survives, exit 3
    while the cut falls in the data section, 0 once only summary bytes are gone, 1 (one line, no output)
    when nothing beyond the header is left."""
    d = original.data
    chunk_spans = [s for s, _ in original.chunks]
    cuts = {5, 8, 20, chunk_spans[0].offset + 3, chunk_spans[1].offset, chunk_spans[2].offset + 100,
            chunk_spans[3].end, chunk_spans[3].end + 5, chunk_spans[-1].end + 3, original.summary_start - 1,
            original.summary_start, original.summary_start + 40, len(d) - 8, len(d) - 3}
    readable_from = original.first("metadata").end
    for k, cut in enumerate(sorted(cuts)):
        case = tmp_path / f"cut{k}"
        case.mkdir()
        if cut < readable_from:
            path = case / "damaged.mcap"
            path.write_bytes(d[:cut])
            res = _cli("recover", "--in-place", str(path), cwd=case)
            assert res.returncode == 1 and len(res.stderr.strip().splitlines()) == 1, (cut, res.stderr)
            assert "not an MCAP file" in res.stderr or "nothing readable" in res.stderr
            assert path.read_bytes() == d[:cut] and not (case / "damaged.original.mcap").exists()
            continue
        got = _recover_in_place(original, d[:cut], case, expect_lost=cut < original.summary_start,
                                must_keep=original.survivors_if(range(cut, len(d))))
        before = sum(len(m) for s, m in original.chunks if s.end <= cut)
        assert len(got) == before, cut


@pytest.mark.parametrize("which", ["inside a chunk", "across two chunks", "a message index",
                                   "several chunks"])
def test_zero_filled_range(original, tmp_path, which):
    """A range of zeros (a lost disk block): the chunks it touches are lost, every other survives."""
    c = [s for s, _ in original.chunks]
    mi = original.first("message_index", 3)
    lo, hi = {"inside a chunk": (c[2].offset + 60, c[2].offset + 600),
              "across two chunks": (c[2].end - 200, c[3].offset + 30),
              "a message index": (mi.offset, mi.end),
              "several chunks": (c[1].offset + 10, c[4].offset + 10)}[which]
    damaged = original.data[:lo] + bytes(hi - lo) + original.data[hi:]
    _recover_in_place(original, damaged, tmp_path, must_keep=original.survivors_if(range(lo, hi)))


def test_duplicated_chunk_is_read_once(original, tmp_path):
    """A chunk and its message indexes written twice (a replayed write): every message once, exit 0."""
    span = [s for s, _ in original.chunks][2]
    indexes_end = next(s for s in original.spans if s.offset >= span.end and s.kind != "message_index").offset
    copy = original.data[span.offset:indexes_end]
    damaged = original.data[:indexes_end] + copy + original.data[indexes_end:]
    got = _recover_in_place(original, damaged, tmp_path, expect_lost=False)
    assert len(got) == len(original.messages)


# -- a zip bomb -------------------------------------------------------------------------------------

def _bomb(inflated: int, declared: int) -> bytes:
    """A zstd chunk inflating to `inflated` zero bytes (16 KiB compressed per 512 MiB), declaring
    `declared` uncompressed bytes, with the CRC of the true content."""
    cobj = zstandard.ZstdCompressor().compressobj(size=inflated)
    parts, crc, block = [], 0, bytes(MiB)
    for _ in range(inflated // MiB):
        parts.append(cobj.compress(block))
        crc = zlib.crc32(block, crc)
    parts.append(cobj.flush())
    b = RecordBuilder()
    Chunk(compression="zstd", data=b"".join(parts), message_start_time=0, message_end_time=0,
          uncompressed_crc=crc, uncompressed_size=declared).write(b)
    return b.end()


@pytest.fixture(scope="module")
def bombs() -> dict[str, bytes]:
    return {"honest": _bomb(512 * MiB, 512 * MiB), "lying": _bomb(512 * MiB, MiB)}


def _peak_rss_mib(args: list[str], cwd: Path) -> tuple[subprocess.CompletedProcess, float]:
    """Run `armbridge ARGS` in a fresh process and return it with its peak RSS (MiB)."""
    code = ("import resource, subprocess, sys\n"
            "r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
            "sys.stdout.write(r.stdout); sys.stderr.write(r.stderr)\n"
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\n"
            "sys.exit(r.returncode)")
    res = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "armbridge.cli", *args],
                         capture_output=True, text=True, timeout=300, cwd=cwd,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    *err, rss_kib = res.stderr.strip().splitlines()
    return subprocess.CompletedProcess(res.args, res.returncode, res.stdout, "\n".join(err)), int(rss_kib) / 1024


@pytest.mark.parametrize("kind", ["honest", "lying"])
def test_zip_bomb_chunk_is_skipped_within_bounded_memory(original, tmp_path, bombs, kind):
    """A 16 KiB chunk that inflates to 512 MiB, inserted after the third chunk, declaring its true
    size (above the limit: not inflated) or 1 MiB (inflation stops at the declared size): skipped and
    reported, every real message survives, exit 3; recover and analyze stay below 200 MiB peak RSS."""
    span = [s for s, _ in original.chunks][2]
    at = next(s for s in original.spans if s.offset >= span.end and s.kind != "message_index").offset
    damaged = original.data[:at] + bombs[kind] + original.data[at:]
    got = _recover_in_place(original, damaged, tmp_path, expect_lost=True)
    assert len(got) == len(original.messages)
    path = tmp_path / "bomb.mcap"
    path.write_bytes(damaged)
    res, rss = _peak_rss_mib(["recover", str(path), "-o", str(tmp_path / "out.mcap")], tmp_path)
    assert res.returncode == 3 and ("above the limit" in res.stdout or "inflates to more than" in res.stdout)
    assert rss < 200, f"recover peaked at {rss:.0f} MiB"
    for jobs in ("1", "2"):
        res, rss = _peak_rss_mib(["analyze", "--jobs", jobs, str(path)], tmp_path)
        assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
        assert "damaged recording" in res.stderr
        assert rss < 200, f"analyze --jobs {jobs} peaked at {rss:.0f} MiB"


# -- what is not a recording at all --------------------------------------------------------------------

@pytest.mark.parametrize("content,needle", [(b"", "not an MCAP file (empty: 0 bytes)"),
                                            (b"PK\x03\x04 a zip file" * 10, "not an MCAP file"),
                                            (b"\x89MCAP0\r\n" + bytes(5000), "nothing readable"),
                                            (b"\x89MCAP0\r\n" + os.urandom(5000), "nothing readable")])
def test_nothing_readable_is_an_error_not_success(tmp_path, content, needle):
    """A 0-byte file, a file that is not MCAP, and an MCAP magic followed by zeros or noise: exit 1,
    one line naming the file and the reason, nothing written, the file untouched."""
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    for args in (["recover", str(path)], ["recover", "--in-place", str(path)]):
        res = _cli(*args, cwd=tmp_path)
        assert res.returncode == 1 and "Traceback" not in res.stderr
        assert res.stderr.strip().splitlines() == [res.stderr.strip()] and needle in res.stderr, res.stderr
        assert str(path) in res.stderr
        assert path.read_bytes() == content
        assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


# -- the reader sees what recover sees ----------------------------------------------------------------

@pytest.mark.parametrize("damage", ["first chunk body", "zeroed chunks", "torn end"])
@pytest.mark.parametrize("jobs", [1, 2])
def test_load_session_reads_damaged_files_like_recover(original, tmp_path, damage, jobs):
    """load_session (behind analyze, replay, export, view) on a damaged file: no exception, the same
    messages counted as recover keeps, the damage in `errors` with its byte range."""
    c = [s for s, _ in original.chunks]
    d = original.data
    damaged = {"first chunk body": _flip(d, c[0].offset + 200, 2),
               "zeroed chunks": d[:c[1].offset + 10] + bytes(c[3].offset - c[1].offset) + d[c[3].offset + 10:],
               "torn end": d[:c[-2].offset + 77]}[damage]
    path = tmp_path / "damaged.mcap"
    path.write_bytes(damaged)
    session = load_session(path, jobs=jobs)
    res = _cli("recover", str(path), "-o", str(tmp_path / "out.mcap"), cwd=tmp_path)
    assert res.returncode == 3
    assert sum(session.message_counts.values()) == len(_read_back(tmp_path / "out.mcap"))
    assert session.errors and all(e.path == str(path) for e in session.errors)
    assert any(e.end is not None and e.end > e.offset >= 0 for e in session.errors)


def test_analyze_reports_damage_and_uses_the_rest(tmp_path):
    """`armbridge analyze` on a synthetic session whose first chunk (the one defining every channel) is
    damaged: exit 1, the damage on stderr, the figures from the other chunks (ticks counted)."""
    path = tmp_path / "s.mcap"
    write_session(path, SessionSpec(idle=50, seg=(200, 150, 100, 150, 150), fault_ticks=100,
                                    late_ticks=(60,), limited={"joint_velocity": (100, 120)}),
                  chunk_size=24 * 1024)
    orig = _describe(path)
    first = orig.chunks[0][0]
    path.write_bytes(_flip(orig.data, first.offset + first.length // 2, 4))
    res = _cli("analyze", "--jobs", "1", "--json", str(path), cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert "damaged recording" in res.stderr and "chunk" in res.stderr
    result = json.loads(res.stdout)
    lost = sum(1 for m in orig.chunks[0][1] if m[0] == "/bridge/timing")
    total = sum(1 for m in orig.messages if m[0] == "/bridge/timing")
    assert result["ticks"] == total - lost > 0


# -- past the list: random damage anywhere --------------------------------------------------------------

@pytest.mark.slow  # run by .ci/run's second step (pytest -m slow), not the default run
@pytest.mark.parametrize("how", ["bit", "bytes"])
def test_random_damage_anywhere_costs_only_the_chunks_it_touches(original, tmp_path, how):
    """60 random single-bit flips, or 60 random ranges (4 B to 5 KB of zeros or noise), anywhere in the
    file (seeded): recover (the API: the CLI is the same code, tested above) never invents or doubles a
    message, keeps every message of every chunk the damage did not touch, and reports a loss (3)
    whenever a message is missing; a report of 0 means nothing was lost. Only damage that touches a
    metadata record, an attachment or the data-end record may report 3 with every message kept."""
    from armbridge.recorder.recover import recover
    rng = random.Random(f"{how}-{original.path.name}")
    whole = Counter(original.messages)
    src, out = tmp_path / "damaged.mcap", tmp_path / "out.mcap"
    for _ in range(60):
        at = rng.randrange(8, len(original.data))
        if how == "bit":
            n, damaged = 1, _flip(original.data, at, rng.randrange(8))
        else:
            n = rng.choice([4, 16, 300, 5000])
            junk = bytes(n) if rng.random() < 0.5 else rng.randbytes(n)
            damaged = original.data[:at] + junk[:len(original.data) - at] + original.data[at + n:]
        src.write_bytes(damaged)
        report = recover(src, out, force=True)
        got = Counter(_read_back(out))
        assert not got - whole and max(got.values(), default=1) == 1, (at, n)
        assert not original.survivors_if(range(at, at + n)) - got, (at, n, report.summary())
        touched = {s.kind for s in original.spans if s.offset < at + n and at < s.end}
        if sum(got.values()) < len(original.messages):
            assert report.exit_status == 3, (at, n)
        elif not touched & {"metadata", "attachment", "data_end"}:
            assert report.exit_status == 0, (at, n, report.summary())
        assert src.read_bytes() == damaged  # the source untouched
