"""The recording contract (armbridge.recorder.Sink), held by both sinks: the thread sink and the process sink
(a real child process behind real pipes). Every file is read back with the reference `mcap` readers.
What only one sink does stays in tests/test_recorder.py and tests/test_recorder_process.py."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
import time

import pytest

from armbridge import topics
from armbridge.recorder import (
    DiskFullError,
    ProcessRecorder,
    RecorderConfig,
    RecorderError,
    RecordingWriter,
    Sink,
    ThreadRecorder,
    part_path,
)
from armbridge.recorder.recover import TolerantReader, recover
from recorder_helpers import (
    ATTACHMENTS,
    METADATA,
    READERS,
    alive,
    conforms,
    log_times,
    read_attachments,
    read_messages,
    read_metadata,
    sample_messages,
    summary,
    timing,
    wait_for,
)
from tests.e2e import tmpfs


@pytest.fixture(params=["thread", "process"])
def sink(request, tmp_path):
    """make(**RecorderConfig fields, on_error=None) -> a new sink of this kind; `make.kind` names it.
    Every sink made is closed at the end, so no test leaves a recorder process behind."""
    cls = ThreadRecorder if request.param == "thread" else ProcessRecorder
    made: list[Sink] = []

    def make(**kw) -> Sink:
        on_error = kw.pop("on_error", None)
        cfg = RecorderConfig(out_dir=kw.pop("out_dir", tmp_path / "logs"), prefix=kw.pop("prefix", "session"),
                             min_free_bytes=kw.pop("min_free_bytes", 0), **kw)
        rec = cls(cfg, metadata=METADATA, attachments=ATTACHMENTS, on_error=on_error)
        made.append(rec)
        return rec

    make.kind = request.param
    yield make
    for rec in made:
        rec.close(timeout=30)


@contextlib.contextmanager
def stalled(rec: Sink, monkeypatch):
    """The sink's writer stops taking messages until the block ends: the process sink's child is
    stopped (SIGSTOP), the thread sink's thread waits inside the writer core."""
    if isinstance(rec, ProcessRecorder):
        os.kill(rec.pid, signal.SIGSTOP)
        try:
            yield
        finally:
            os.kill(rec.pid, signal.SIGCONT)
        return
    gate = threading.Event()
    real = RecordingWriter.write

    def held(self, *args, **kw):
        gate.wait(30)
        return real(self, *args, **kw)

    monkeypatch.setattr(RecordingWriter, "write", held)
    try:
        yield
    finally:
        gate.set()


def until_parts(rec: Sink, n: int) -> bool:
    """Wait for the sink to have made `n` files (flushing: the process sink rotates at a hand-over)."""
    return wait_for(lambda: (rec.flush(), len(rec.paths) >= n)[1])


# ---- content ---------------------------------------------------------------------------------------
def test_every_message_reads_back_exactly_in_write_order(sink):
    """Typed topics and raw frames (bytes, bytearray, memoryview, through write_raw and a link tap) come
    back from both reference readers in the order written, over several chunks: raw frames as exact
    bytes on /mavlink/{rx,tx}/<link> (encoding mavlink, no schema, the read id as sequence), typed topics
    with their jsonschema schema, JSON equal to what was written with NaN/inf as null and conforming to the
    schema, log and publish times as given; metadata and attachment in the file; the counters agree."""
    rec = sink(chunk_bytes=4_000).start()
    assert isinstance(rec, Sink) and rec.started
    msgs = sample_messages()
    tap = rec.tap("link0")
    expect = []
    t = 1_700_000_000_000_000_000
    for i in range(300):
        raw = bytes([0xFD, i % 251]) + i.to_bytes(4, "little")
        if i % 3 == 0:
            assert rec.write_raw("arm", "rx", raw, t + 10 * i, i // 2)
            expect.append(("/mavlink/rx/arm", t + 10 * i, t + 10 * i, raw, i // 2))
        elif i % 3 == 1:
            assert tap("tx", bytearray(raw) if i % 2 else memoryview(raw), t + 10 * i, 7)
            expect.append(("/mavlink/tx/link0", t + 10 * i, t + 10 * i, raw, 7))
        topic = list(msgs)[i % len(msgs)]
        publish = t + 10 * i + 2 if i % 2 else None
        assert rec.write(topic, t + 10 * i + 1, msgs[topic], publish_time_ns=publish)
        expect.append((topic, t + 10 * i + 1, publish or t + 10 * i + 1, topics.encode(msgs[topic]), None))
        if i % 7 == 0:
            rec.flush()
    rec.close()
    st = rec.stats
    assert (st.enqueued, st.written, st.dropped, st.rejected, st.error) == (len(expect), len(expect), 0, 0, None)
    assert st.current_file is None and st.files == rec.paths == [part_path(rec.config.out_dir, "session", 0)]
    assert st.bytes_written == rec.paths[0].stat().st_size
    for reader_cls in READERS:
        got = read_messages(rec.paths[0], reader_cls)
        assert [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in got] == [e[:4] for e in expect]
        for (s, c, m), e in zip(got, expect):
            if c.topic.startswith("/mavlink/"):
                assert (s, c.message_encoding, c.schema_id, m.sequence) == (None, "mavlink", 0, e[4])
                assert dict(c.metadata) == topics.RAW_READ_ID_METADATA
                continue
            entry = topics.SCHEMAS[c.topic]
            assert (s.name, s.encoding, s.data, c.message_encoding) == (entry.name, "jsonschema", entry.data, "json")
            assert b"NaN" not in m.data and b"Infinity" not in m.data
            assert json.loads(m.data) == topics.json_safe(msgs[c.topic])
            assert conforms(json.loads(m.data), json.loads(s.data)), c.topic
        assert read_metadata(rec.paths[0], reader_cls)["armbridge"] == METADATA["armbridge"]
        assert read_attachments(rec.paths[0], reader_cls) == ATTACHMENTS
    js = json.loads(next(m.data for _, c, m in got if c.topic == topics.JOINT_STATE))
    assert js["position"][4] is None and js["velocity"][4] is None
    s = summary(rec.paths[0])
    assert s.statistics.message_count == len(expect) and len(s.chunk_indexes) > 3


def test_caller_errors_raise_and_bad_values_are_counted_rejections(sink, caplog):
    """An unknown topic, a direction other than rx/tx or raw bytes that are not bytes raise in the caller
    (programming errors); an unencodable message or a timestamp outside [0, 2**64) ns is a counted,
    logged rejection, and the recording goes on."""
    rec = sink().start()
    with pytest.raises(ValueError, match="unknown topic"):
        rec.write("/no/such/topic", 1, {})
    with pytest.raises(ValueError, match="direction"):
        rec.write_raw("arm", "sideways", b"\xfd", 1)
    with pytest.raises(TypeError):
        rec.write_raw("arm", "rx", 5, 1)  # an int would become 5 zero bytes
    with pytest.raises(TypeError):
        rec.write_raw("arm", "rx", "text", 1)
    with caplog.at_level(logging.ERROR, logger="armbridge.recorder"):
        rec.write(topics.BRIDGE_STATE, 1, {"state": object()})
        rec.write(topics.BRIDGE_STATE, -5, sample_messages()[topics.BRIDGE_STATE])
        rec.write(topics.BRIDGE_STATE, None, sample_messages()[topics.BRIDGE_STATE])
        rec.write_raw("arm", "rx", b"\xfd", 2**64)
        assert rec.write(topics.BRIDGE_STATE, 2, sample_messages()[topics.BRIDGE_STATE])
        rec.close()
    assert rec.error is None
    st = rec.stats
    assert (st.rejected, st.dropped, st.written) == (4, 4, 1)
    assert log_times(rec.paths[0]) == [2]
    assert "cannot record a /bridge/state message" in caplog.text


# ---- back-pressure ---------------------------------------------------------------------------------
def test_a_backlog_drops_are_counted_but_the_critical_lane_never_drops(sink, monkeypatch, caplog):
    """While the writer cannot keep up (stalled) the caller never blocks; once the backlog reaches
    queue_size, write() returns False, every drop is counted and logged, queue_high_water shows the
    backlog, yet critical messages (safety transitions) are still taken; afterwards exactly the accepted
    messages are in the file, in order."""
    q = 2000
    rec = sink(queue_size=q).start()
    payload = os.urandom(300)
    results, slowest = [], 0.0
    with stalled(rec, monkeypatch):
        for i in range(3 * q + 2000):  # well past the queue_size, and the process sink's pipe
            t0 = time.perf_counter()
            results.append(rec.write_raw("arm", "rx", payload, i))
            rec.flush()
            slowest = max(slowest, time.perf_counter() - t0)
        critical = [rec.write(topics.BRIDGE_STATE, 100_000 + k, sample_messages()[topics.BRIDGE_STATE],
                              critical=True) for k in range(10)]
        rec.flush()
        assert slowest < 0.5, f"a write blocked for {slowest:.3f} s"  # generous: a non-blocking call
        accepted = [i for i, ok in enumerate(results) if ok]
        assert 0.9 * q <= len(accepted) <= 1.05 * q + 1 and results[-1] is False
        assert critical == [True] * 10
        assert rec.stats.dropped == results.count(False)
        assert rec.stats.queue_high_water >= 0.9 * q
    with caplog.at_level(logging.WARNING, logger="armbridge.recorder"):
        rec.close()
    assert "recorder dropped" in caplog.text
    if sink.kind == "process":
        assert "messages behind" in caplog.text
    st = rec.stats
    assert st.written == len(accepted) + 10 and st.dropped == len(results) - len(accepted)
    assert log_times(rec.paths[0]) == accepted + [100_000 + k for k in range(10)]


# ---- close, rotation -------------------------------------------------------------------------------
def test_close_drains_everything_is_idempotent_and_writes_outside_a_session_are_dropped(sink):
    """A write before start() returns False and is counted; close() writes everything accepted, finishes
    the file (summary, index) and can be called again; later writes return False and are counted."""
    rec = sink()
    assert rec.write(topics.BRIDGE_TIMING, 1, timing(1)) is False
    assert not rec.started and rec.stats.dropped == 1
    rec.start()
    for i in range(2000):
        rec.write_raw("arm", "tx", i.to_bytes(4, "little"), i)
    rec.close()
    rec.close()
    assert rec.write_raw("arm", "tx", b"x", 1) is False
    assert rec.write(topics.BRIDGE_TIMING, 2, timing(2)) is False
    st = rec.stats
    assert (st.written, st.dropped, st.current_file) == (2000, 3, None)
    s = summary(rec.paths[0])
    assert s.statistics.message_count == 2000 and s.chunk_indexes
    assert log_times(rec.paths[0]) == list(range(2000))


def test_rotate_makes_complete_parts_with_the_metadata_and_continued_sequences(sink):
    """rotate() finishes the part and continues in `<prefix>-001.mcap`, ...; every part is complete and
    independently valid for both readers, with the metadata, a `recording` record naming its part and
    the previous file, and the config.toml attachment; what was written before a rotation is in the part
    before it; MCAP sequence numbers continue per topic across parts."""
    rec = sink().start()
    for part in range(3):
        for i in range(50):
            rec.write_raw("arm", "rx", b"\xfd" + bytes([part, i]), part * 1000 + i)
            rec.write(topics.BRIDGE_TIMING, part * 1000 + i, timing(i))
        if part < 2:
            rec.rotate()
            assert until_parts(rec, part + 2)
    rec.close()
    assert rec.paths == [part_path(rec.config.out_dir, "session", k) for k in range(3)]
    assert [p.name for p in rec.paths] == ["session.mcap", "session-001.mcap", "session-002.mcap"]
    for k, path in enumerate(rec.paths):
        assert sorted(set(log_times(path))) == [k * 1000 + i for i in range(50)]
        s = summary(path)
        assert s is not None and s.chunk_indexes and len(s.metadata_indexes) == 3
        for reader_cls in READERS:
            md = read_metadata(path, reader_cls)
            assert md["armbridge"] == METADATA["armbridge"] and md["geometry"] == METADATA["geometry"]
            assert md["recording"]["part"] == str(k) and md["recording"]["prefix"] == "session"
            assert md["recording"]["previous_file"] == ("" if k == 0 else rec.paths[k - 1].name)
            assert read_attachments(path, reader_cls) == ATTACHMENTS
            assert len(read_messages(path, reader_cls)) == 100
    seqs = [m.sequence for p in rec.paths for _, c, m in read_messages(p) if c.topic == topics.BRIDGE_TIMING]
    assert seqs == list(range(150))


def test_rotation_by_size_loses_and_repeats_nothing(sink):
    """With rotate_bytes set, a new part starts once a file reaches that size; every message is in
    exactly one part, in order, and each part is valid with its metadata."""
    rec = sink(rotate_bytes=40_000, chunk_bytes=8_000).start()
    for i in range(1000):  # incompressible, so the file size tracks what is written
        rec.write_raw("arm", "rx", os.urandom(50 + i % 150), i)
    rec.close()
    assert len(rec.paths) >= 3, rec.paths
    for path in rec.paths:
        assert path.stat().st_size < 40_000 + 16_000
        assert "armbridge" in read_metadata(path)
    assert [t for p in rec.paths for t in log_times(p)] == list(range(1000))


# ---- crash safety, failures ------------------------------------------------------------------------
def test_closed_chunks_reach_the_file_while_recording(sink):
    """While recording, each chunk is closed and written within about chunk_seconds: a reader of the
    still-open file finds every message written earlier, and `written` counts them."""
    rec = sink(chunk_seconds=0.2).start()
    for i in range(100):
        rec.write_raw("arm", "rx", b"\xfd" + bytes([i]), i)
    rec.flush()
    assert wait_for(lambda: [m.log_time for _, _, m in TolerantReader(rec.paths[0])] == list(range(100)))
    assert wait_for(lambda: rec.stats.written == 100) and rec.stats.current_file == rec.paths[0]
    rec.close()


def test_a_full_disk_stops_the_recording_at_the_last_whole_record(sink, tmp_path):
    """A real 1 MiB tmpfs fills up: DiskFullError in `error`, on_error called once, later writes dropped,
    every message either written or counted as dropped; the file ends at a record boundary (no torn
    record: the failed write was truncated away) and holds every message written, in order, and
    `recover` turns it into an indexed file holding the same."""
    with tmpfs(tmp_path / "tiny", "size=1m") as mnt:
        errors = []
        rec = sink(out_dir=mnt, prefix="full", chunk_bytes=64_000, on_error=errors.append).start()
        i = 0
        while rec.error is None and i < 100_000:
            rec.write_raw("arm", "rx", os.urandom(200), i)  # the error may land mid-loop
            i += 1
            if i % 500 == 0:
                rec.flush()
                time.sleep(0.005)
        assert wait_for(lambda: rec.error is not None)
        assert rec.write_raw("arm", "rx", b"\xfd", i) is False
        rec.close()
        assert isinstance(rec.error, DiskFullError) and "disk full" in str(rec.error)
        assert errors == [rec.error] and rec.stats.error.startswith("DiskFullError")
        st = rec.stats
        assert st.written > 1000 and st.written + st.dropped == i + 1
        tolerant = TolerantReader(rec.paths[0])
        assert [m.log_time for _, _, m in tolerant] == list(range(st.written))
        assert tolerant.error is None, tolerant.error
        report = recover(rec.paths[0], tmp_path / "recovered.mcap")
        assert report.messages_recovered == st.written
        assert summary(tmp_path / "recovered.mcap").statistics.message_count == st.written


def test_start_refuses_an_existing_file_or_too_little_space_and_leaves_nothing_running(sink, tmp_path):
    """An existing first part is never overwritten: start() raises RecorderError naming it; free space
    below min_free_bytes is a DiskFullError from start(); nothing keeps running after either."""
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "session.mcap").write_bytes(b"keep me")
    threads = threading.active_count()
    for rec, error, match in ((sink(), RecorderError, "exists"),
                              (sink(prefix="other", min_free_bytes=2**62), DiskFullError, "min_free_bytes")):
        with pytest.raises(error, match=match):
            rec.start()
        assert getattr(rec, "pid", None) is None or wait_for(lambda: not alive(rec.pid), 10)
        assert rec.write(topics.BRIDGE_TIMING, 1, timing(1)) is False
    assert (tmp_path / "logs" / "session.mcap").read_bytes() == b"keep me"
    assert not (tmp_path / "logs" / "other.mcap").exists()
    assert threading.active_count() == threads
