"""The MCAP writer core and the thread sink, checked by reading real files back with the reference `mcap`
readers. What both sinks must do is tests/test_recorder_contract.py; the topic schemas are here too."""

from __future__ import annotations

import errno
import json
import os
import time
from pathlib import Path

import pytest
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Message

from armbridge import topics
from armbridge.recorder import DiskFullError, McapFile, RecorderConfig, RecordingWriter, ThreadRecorder, writer
from armbridge.recorder.recover import TolerantReader, recover
from recorder_helpers import ATTACHMENTS, METADATA, NAN, log_times, read_messages, summary, timing, wait_for


def make(tmp_path: Path, **kw) -> ThreadRecorder:
    on_error = kw.pop("on_error", None)
    cfg = RecorderConfig(out_dir=tmp_path / "logs", prefix=kw.pop("prefix", "session"), min_free_bytes=0, **kw)
    return ThreadRecorder(cfg, metadata=METADATA, attachments=ATTACHMENTS, on_error=on_error)


def core(tmp_path: Path, **kw) -> RecordingWriter:
    """The writer core alone, driven with explicit times (as the sinks drive it)."""
    cfg = RecorderConfig(out_dir=tmp_path / "logs", prefix="core", min_free_bytes=0, **kw)
    return RecordingWriter(cfg, METADATA, ATTACHMENTS)


# ---- topics ----------------------------------------------------------------------------------------
def test_schemas_are_documents_with_title_properties_units_required():
    """Every registered schema is a JSON Schema object with a title, described properties and 'required';
    armbridge's own schemas give units on their physical fields."""
    for topic, entry in topics.SCHEMAS.items():
        doc = json.loads(entry.data)
        assert doc["type"] == "object" and doc["title"] == entry.name and doc["required"], topic
        assert all("description" in p for p in doc["properties"].values()), topic
    js = topics.SCHEMAS[topics.JOINT_STATE].schema["properties"]
    assert js["position"]["unit"] == "rad" and js["velocity"]["unit"] == "rad/s"
    assert topics.SCHEMAS[topics.PATIENT_SIGNALS].schema["properties"]["v_w"]["unit"] == "m/s"
    assert json.loads(topics.SCHEMAS[topics.TF].data)["title"] == "foxglove.FrameTransforms"


def test_json_safe_and_encode_turn_non_finite_into_null():
    """Non-finite floats (also numpy's) become null, tuples/arrays become lists; unknown types are a
    clear TypeError."""
    np = pytest.importorskip("numpy")
    value = {"a": (1.0, NAN, -float("inf")), "b": np.array([1.5, np.nan]), "c": np.float32(2.5), "d": np.int64(3)}
    assert json.loads(topics.encode(value)) == {"a": [1.0, None, None], "b": [1.5, None], "c": 2.5, "d": 3}
    assert topics.encode({"x": 1}) == b'{"x":1}'
    with pytest.raises(TypeError):
        topics.encode({"x": object()})


# ---- the writer core -------------------------------------------------------------------------------
def test_the_hand_packed_message_record_is_the_one_mcap_writes(tmp_path):
    """McapFile packs a message record's head itself (speed): the file holds, byte for byte, what
    mcap.records.Message writes, with sequence and times at their limits."""
    path = tmp_path / "m.mcap"
    f = McapFile(path, chunk_compression="none")
    f.start()
    cases = [(1, 0, 0, b"", 0), (65535, 2**64 - 1, 2**63, b"\xfd" * 300, 2**32 - 1), (3, 5, 7, b"x", 12345)]
    expected = RecordBuilder()
    for cid, log_time, pub, data, seq in cases:
        f.add_message(cid, log_time, pub, data, seq)
        Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=pub, data=data).write(expected)
    assert f.flush_chunk() == 3
    f.close()
    assert expected.end() in path.read_bytes()  # the uncompressed chunk holds the three records in a row


def test_recover_writes_its_output_with_the_writer_core(tmp_path):
    """`armbridge recover` rebuilds a file through McapFile: the output's header names armbridge (or the
    source's library), and the reference reader finds every message, metadata record and attachment."""
    w = core(tmp_path)
    w.open()
    for i in range(300):
        w.write(topics.BRIDGE_TIMING, topics.encode(timing(i)), i, i, topics.SCHEMAS[topics.BRIDGE_TIMING])
    w.tick(time.monotonic() + 10)  # closes the chunk: on disk
    out = tmp_path / "out.mcap"
    report = recover(w.files[0], out)  # the source was never finished: no summary
    assert report.messages_recovered == 300 and report.lost  # cut short, by design of the test
    with open(out, "rb") as fh:
        r = make_reader(fh)
        assert r.get_header().library == writer.LIBRARY
        assert [m.log_time for _, _, m in r.iter_messages()] == list(range(300))
        assert {m.name for m in r.iter_metadata()} == {"armbridge", "geometry", "recording"}
        assert {a.name for a in r.iter_attachments()} == set(ATTACHMENTS)
    w.finish()


def test_chunk_age_fsync_and_time_rotation_follow_the_config(tmp_path, monkeypatch):
    """tick(now): a chunk older than chunk_seconds is written, the file is fsync'ed after a chunk was
    written but at most every SYNC_PERIOD_S, and a part older than rotate_seconds is finished (and
    fsync'ed) and the next one opened."""
    syncs = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (syncs.append(fd), real_fsync(fd)))
    w = core(tmp_path, chunk_seconds=5.0, rotate_seconds=100.0, rotate_bytes=None)
    w.open()
    w.write("/mavlink/rx/arm", b"\xfd", 1, 1)
    t0 = time.monotonic()  # after the chunk opened: every age below is at least what it says
    w.tick(t0 + 0.1)
    assert w.written == 0 and not syncs  # the chunk is younger than chunk_seconds
    w.tick(t0 + 5.1)
    assert w.written == 1 and len(syncs) == 1  # written and fsync'ed
    w.write("/mavlink/rx/arm", b"\xfd", 2, 2)
    w.tick(t0 + 5.2)
    assert w.written == 2 and len(syncs) == 1  # written, but the last fsync was 0.1 s ago
    w.tick(t0 + 5.1 + writer.SYNC_PERIOD_S)
    assert len(syncs) == 2
    w.tick(t0 + 6.0 + writer.SYNC_PERIOD_S)
    assert len(syncs) == 2 and len(w.files) == 1  # nothing new to sync
    w.write("/mavlink/rx/arm", b"\xfd", 3, 3)
    w.tick(t0 + 100.5)  # the chunk is old (written, fsync'ed), the part too (finished, fsync'ed)
    assert len(w.files) == 2 and w.current_file == w.files[1] and len(syncs) == 4
    w.finish()
    assert [t for p in w.files for t in log_times(p)] == [1, 2, 3]


def test_rotation_by_size_smaller_than_the_metadata_makes_no_empty_parts(tmp_path):
    """A rotate_bytes below the size of a part's metadata and attachment still rotates only after a
    message has been recorded in the part: no endless stream of empty parts."""
    w = core(tmp_path, rotate_bytes=100)
    w.open()
    now = time.monotonic()
    for _ in range(5):
        w.tick(now)
    assert len(w.files) == 1
    for i in range(3):
        w.write("/mavlink/rx/arm", b"\xfd", i, i)
        w.tick(now)
        w.tick(now)
        assert len(w.files) == i + 2
    w.finish()
    assert [len(read_messages(p)) for p in w.files] == [1, 1, 1, 0]


# ---- the thread sink: failures -----------------------------------------------------------------------
class _FullDisk:
    """Replaces the writer core's file write: accepts `budget` bytes (the last write partially), then
    raises ENOSPC, or only once when `transient`."""

    def __init__(self, budget: int, transient: bool = False):
        self.budget = budget
        self.transient = transient
        self.failed = 0

    def __call__(self, fd, data):
        if self.budget <= 0 and not (self.transient and self.failed):
            self.failed += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if self.transient and self.failed:
            return os.write(fd, data)
        n = os.write(fd, bytes(data[: min(len(data), self.budget)]))
        self.budget -= n
        return n


@pytest.mark.parametrize("transient", [False, True], ids=["disk-stays-full", "space-comes-back"])
def test_enospc_stops_recording_cleanly(tmp_path, monkeypatch, transient):
    """ENOSPC in the middle of a write (part of it written): the file is truncated back to its last whole
    record, DiskFullError in `error`, on_error once; if space comes back for the summary the file is
    finished and indexed, otherwise `recover` makes it valid."""
    errors = []
    rec = make(tmp_path, chunk_bytes=2000, on_error=errors.append).start()
    monkeypatch.setattr(writer, "write_fd", _FullDisk(20_000, transient))
    i = 0
    while rec.error is None and i < 20_000:
        rec.write_raw("arm", "rx", os.urandom(100), i)
        i += 1
        if i % 200 == 0:
            time.sleep(0.01)
    assert wait_for(lambda: rec.error is not None and errors)
    rec.close()
    monkeypatch.undo()  # recover writes through the writer core too
    assert isinstance(rec.error, DiskFullError) and len(errors) == 1 and errors[0] is rec.error
    st = rec.stats
    assert st.written + st.dropped == i and st.written > 0
    tolerant = TolerantReader(rec.paths[0])
    assert [m.log_time for _, _, m in tolerant] == list(range(st.written))
    assert tolerant.error is None  # truncated back to a record boundary: no torn record
    if transient:
        assert tolerant.complete and summary(rec.paths[0]).statistics.message_count == st.written
    else:
        assert not tolerant.complete
        report = recover(rec.paths[0], tmp_path / "recovered.mcap")
        assert report.messages_recovered == st.written
        assert summary(tmp_path / "recovered.mcap").statistics.message_count == st.written


def test_free_space_below_minimum_stops_and_the_file_is_finished(tmp_path, monkeypatch):
    """When free space drops below min_free_bytes (checked every SPACE_PERIOD_S) the writer core raises
    DiskFullError naming it, and abort() still finishes the file (summary, index) while there is room.
    (What a sink does with a failure: test_enospc_stops_recording_cleanly and the contract suite.)"""
    free = {"bytes": 10**12}
    real = os.statvfs

    class _Vfs:
        def __init__(self, st):
            self.f_frsize, self.f_bavail, self.f_flag = 1, free["bytes"], st.f_flag

    monkeypatch.setattr(writer, "statvfs", lambda p: _Vfs(real(p)))
    w = RecordingWriter(RecorderConfig(out_dir=tmp_path / "logs", prefix="s", min_free_bytes=64 * 2**20), METADATA)
    w.open()
    for i in range(100):
        w.write("/mavlink/rx/arm", b"\xfd", i, i)
    now = time.monotonic()
    w.tick(now + writer.SPACE_PERIOD_S)  # checked: enough
    free["bytes"] = 10 * 2**20
    w.tick(now + writer.SPACE_PERIOD_S * 1.5)  # not checked again yet
    with pytest.raises(DiskFullError, match="min_free_bytes"):
        w.tick(now + writer.SPACE_PERIOD_S * 2)
    assert w.abort() == 0
    assert summary(w.files[0]).statistics.message_count == 100 == w.written


def test_unexpected_exception_on_recorder_thread_is_reported(tmp_path, monkeypatch):
    """The recorder thread never dies silently: any exception becomes `error`, is logged, and reaches
    on_error; the file written so far stays readable."""
    errors = []
    rec = make(tmp_path, on_error=errors.append, chunk_seconds=0.05).start()
    rec.write_raw("arm", "rx", b"\xfd", 1)
    assert wait_for(lambda: rec.stats.written == 1)  # on disk

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(McapFile, "add_message", boom)
    rec.write_raw("arm", "rx", b"\xfd", 2)
    assert wait_for(lambda: errors)
    rec.close()
    assert isinstance(rec.error, RuntimeError) and rec.stats.error == "RuntimeError: boom"
    assert log_times(rec.paths[0]) == [1]
