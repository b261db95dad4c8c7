"""The MCAP recorder, checked by reading real files back with the reference `mcap` readers."""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, SeekingReader

from bridge import recorder as recorder_mod
from bridge import topics
from bridge.recorder import DiskFullError, Recorder, RecorderConfig, RecorderError, part_path
from bridge.recover import TolerantReader, recover
from tests.e2e import tmpfs

READERS = [SeekingReader, NonSeekingReader]
METADATA = {
    "armbridge": {"version": "0.1.0", "dialect_hash": "abc123", "started_utc": "2026-12-13T20:15:00+00:00",
                  "config_toml": "[recording]\ndir = 'logs'\n", "calibration": "{}"},
    "geometry": {"a": "0.04", "l": "0.28", "limits": json.dumps({"gamma_e": [0.05, 3.0]})},
}
ATTACHMENTS = {"config.toml": ("application/toml", b"[recording]\ndir = 'logs'\n")}
NAN = float("nan")


def sample_messages() -> dict[str, dict]:
    """One realistic message per typed topic, with non-finite values where the daemon could make them."""
    return {
        topics.JOINT_STATE: {"seq": 7, "t_device": topics.seconds_nanos(123_456_789), "position": [0.1, -0.2, 0.3, 1.2, NAN],
                             "velocity": [0.0, 0.01, -0.02, 0.5, float("inf")], "s4_position": -0.6,
                             "s4_velocity": 0.0, "flags": [0, 0, 0, 1, 0, 0], "setpoint_seq": 6},
        topics.SETPOINT: {"seq": 8, "state_seq": 7, "velocity": [0.0, 0.1, -0.1, 0.2, 0.0, 0.0], "zero": False},
        topics.PATIENT_SIGNALS: {"seq": 3, "t_device": topics.seconds_nanos(99), "raw": [49152, 32768, 16384, 32768],
                                 "u": [1.0, 0.0, -1.0], "v_w": 0.15, "phi": 0.0, "theta": -math.pi / 2,
                                 "buttons": 1, "selector": "TANGENTIAL", "valid": True, "reason": ""},
        topics.SYNERGY_STATUS: {"mode": "TRANSLATORY",
                                "memory": {"phi": 0.5, "theta": None, "alpha_s": 0.25, "gamma_w": None},
                                "references": {"alpha_s": 0.25, "gamma_w": NAN},
                                "wrist_velocity": [0.1, 0.0, -0.05], "scale": 0.8, "limit": "joint_velocity",
                                "reason": "E at 2.0 rad/s"},
        topics.BRIDGE_STATE: {"state": "ACTIVE", "previous": "DISARMED", "event": "transition",
                              "reason": "arm request"},
        topics.BRIDGE_TIMING: {"state_seq": 7, "t_rx": topics.seconds_nanos(1_765_650_000_000_001_000),
                                "t_tx": topics.seconds_nanos(1_765_650_000_000_001_500), "latency_ns": 500,
                                "late": False},
        topics.LINK_STATS: {"link": "arm", "up": True, "bytes_in": 1, "bytes_out": 2, "frames_in": 3,
                            "frames_out": 4, "crc_errors": 5, "seq_gaps": 6, "signature_rejects": 7,
                            "reconnects": 8, "dropped_by_recorder": 9, "stale_rejects": 10,
                            "rate_limited": 11},
        topics.TF: {"transforms": [{"timestamp": topics.seconds_nanos(1_700_000_000_123_456_789),
                                    "parent_frame_id": p, "child_frame_id": c,
                                    "translation": {"x": 0.0, "y": 0.0, "z": 0.04},
                                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
                                   for p, c in zip(topics.TF_FRAMES, topics.TF_FRAMES[1:])]},
    }


def conforms(value, schema: dict) -> bool:
    """A small JSON Schema check (type, properties, required, items, min/maxItems, enum, min/max)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        ok = {"object": isinstance(value, dict), "array": isinstance(value, list),
              "string": isinstance(value, str), "boolean": isinstance(value, bool), "null": value is None,
              "integer": isinstance(value, int) and not isinstance(value, bool),
              "number": isinstance(value, (int, float)) and not isinstance(value, bool)}
        if not any(ok[t] for t in types):
            return False
    if "enum" in schema and value not in schema["enum"]:
        return False
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"] or "maximum" in schema and value > schema["maximum"]:
            return False
    if isinstance(value, dict):
        if any(k not in value for k in schema.get("required", [])):
            return False
        for k, sub in schema.get("properties", {}).items():
            if k in value and not conforms(value[k], sub):
                return False
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            return False
        if "items" in schema and not all(conforms(v, schema["items"]) for v in value):
            return False
    return True


def read_messages(path: Path, reader_cls=SeekingReader) -> list:
    with open(path, "rb") as fh:
        return list(reader_cls(fh, validate_crcs=True).iter_messages(log_time_order=False))


def read_metadata(path: Path, reader_cls=SeekingReader) -> dict:
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in reader_cls(fh).iter_metadata()}


def read_attachments(path: Path, reader_cls=SeekingReader) -> dict:
    with open(path, "rb") as fh:
        return {a.name: (a.media_type, a.data) for a in reader_cls(fh).iter_attachments()}


def summary(path: Path):
    with open(path, "rb") as fh:
        return SeekingReader(fh).get_summary()


def make(tmp_path: Path, **kw) -> Recorder:
    on_error = kw.pop("on_error", None)
    cfg = RecorderConfig(out_dir=tmp_path / "logs", prefix=kw.pop("prefix", "session"), min_free_bytes=0, **kw)
    return Recorder(cfg, metadata=METADATA, attachments=ATTACHMENTS, on_error=on_error)


def wait_for(cond, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# ---- content ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("reader_cls", READERS)
def test_every_topic_round_trips_with_schema_and_exact_content(tmp_path, reader_cls):
    """Every typed topic comes back with its declared jsonschema schema, message_encoding json, the exact
    content (NaN/inf written as null, conforming to the schema), and log/publish times as given; raw
    frames come back as exact bytes on /mavlink/{rx,tx}/<link> with encoding mavlink and no schema."""
    msgs = sample_messages()
    frames = [("arm", "rx", bytes(range(0xFD, 0x100)) + b"\x00\x01\x02" * 10, 1_000),
              ("arm", "tx", b"\xfd\x09" + bytes(range(30)), 2_000),
              ("transducer", "rx", b"\xfd" + b"\xff" * 40, 3_000),
              ("link0", "tx", bytearray(b"\xfd\x00\x00"), 4_000)]
    with make(tmp_path) as rec:
        for link, d, raw, t in frames:
            assert rec.write_raw(link, d, raw, t)
        for i, (topic, m) in enumerate(msgs.items()):
            assert rec.write(topic, 10_000 + i, m, publish_time_ns=5_000 + i if i % 2 else None)
    assert rec.error is None
    got = read_messages(rec.paths[0], reader_cls)
    raw_got = [(c.topic, bytes(m.data), m.log_time, m.publish_time, s, c.message_encoding, c.schema_id)
               for s, c, m in got if c.topic.startswith("/mavlink/")]
    assert raw_got == [(topics.raw_topic(link, d), bytes(raw), t, t, None, "mavlink", 0) for link, d, raw, t in frames]
    typed = [(s, c, m) for s, c, m in got if not c.topic.startswith("/mavlink/")]
    assert [c.topic for _, c, _ in typed] == list(msgs)
    for i, (s, c, m) in enumerate(typed):
        entry = topics.SCHEMAS[c.topic]
        assert (s.name, s.encoding, s.data) == (entry.name, "jsonschema", entry.data)
        assert c.message_encoding == "json"
        assert b"NaN" not in m.data and b"Infinity" not in m.data
        decoded = json.loads(m.data)
        assert decoded == topics.json_safe(msgs[c.topic])
        assert conforms(decoded, json.loads(s.data)), c.topic
        assert m.log_time == 10_000 + i
        assert m.publish_time == (5_000 + i if i % 2 else 10_000 + i)
    js = json.loads([m.data for s, c, m in typed if c.topic == topics.JOINT_STATE][0])
    assert js["position"][4] is None and js["velocity"][4] is None
    assert json.loads(topics.SCHEMAS[topics.TF].data)["title"] == "foxglove.FrameTransforms"
    st = summary(rec.paths[0])
    assert st.statistics.message_count == len(frames) + len(msgs)
    assert rec.stats.written == len(frames) + len(msgs) and rec.stats.enqueued == len(frames) + len(msgs)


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


def test_json_safe_and_encode_turn_non_finite_into_null():
    """Non-finite floats (also numpy's) become null, tuples/arrays become lists; unknown types are a
    clear TypeError."""
    np = pytest.importorskip("numpy")
    value = {"a": (1.0, NAN, -float("inf")), "b": np.array([1.5, np.nan]), "c": np.float32(2.5), "d": np.int64(3)}
    assert json.loads(topics.encode(value)) == {"a": [1.0, None, None], "b": [1.5, None], "c": 2.5, "d": 3}
    assert topics.encode({"x": 1}) == b'{"x":1}'
    with pytest.raises(TypeError):
        topics.encode({"x": object()})


def test_unregistered_topic_and_bad_direction_raise_in_the_caller(tmp_path):
    """Writing a topic that has no schema, or a raw frame with a direction other than rx/tx, is a
    programming error and raises ValueError at once."""
    with make(tmp_path) as rec:
        with pytest.raises(ValueError, match="unknown topic"):
            rec.write("/no/such/topic", 1, {})
        with pytest.raises(ValueError, match="direction"):
            rec.write_raw("arm", "sideways", b"\xfd", 1)
    assert rec.stats.enqueued == 0


def test_unencodable_message_is_rejected_counted_and_recording_goes_on(tmp_path, caplog):
    """A message that cannot be JSON (a caller bug) is counted as rejected and dropped, logged, and the
    recorder keeps recording what follows."""
    with caplog.at_level(logging.ERROR, logger="bridge.recorder"), make(tmp_path) as rec:
        rec.write(topics.BRIDGE_STATE, 1, {"state": object()})
        rec.write(topics.BRIDGE_STATE, -5, {"state": "ACTIVE"})  # negative time
        rec.write(topics.BRIDGE_STATE, None, {"state": "ACTIVE"})  # no time
        rec.write_raw("arm", "rx", b"\xfd", 2**64)
        rec.write(topics.BRIDGE_STATE, 2, sample_messages()[topics.BRIDGE_STATE])
        with pytest.raises(TypeError):
            rec.write_raw("arm", "rx", 5, 1)  # an int would become 5 zero bytes
    assert rec.error is None
    assert rec.stats.rejected == 4 and rec.stats.dropped == 4
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == [2]
    assert "cannot record a /bridge/state message" in caplog.text


# ---- metadata, rotation ----------------------------------------------------------------------------
@pytest.mark.parametrize("reader_cls", READERS)
def test_metadata_and_attachments_in_every_rotated_part(tmp_path, reader_cls):
    """rotate() starts a new part `<prefix>-001.mcap`, ...; every part is complete and independently
    valid and carries the armbridge and geometry metadata, a recording record naming its part, and the
    config.toml attachment; the per-topic MCAP sequence numbers continue across parts."""
    rec = make(tmp_path).start()
    for part in range(3):
        for i in range(50):
            rec.write_raw("arm", "rx", b"\xfd" + bytes([part, i]), part * 1000 + i)
            rec.write(topics.BRIDGE_TIMING, part * 1000 + i, sample_messages()[topics.BRIDGE_TIMING])
        if part < 2:
            n_files = len(rec.paths)
            rec.rotate()
            assert wait_for(lambda: len(rec.paths) == n_files + 1)
    rec.close()
    assert rec.paths == [part_path(tmp_path / "logs", "session", k) for k in range(3)]
    assert [p.name for p in rec.paths] == ["session.mcap", "session-001.mcap", "session-002.mcap"]
    total = []
    for k, path in enumerate(rec.paths):
        md = read_metadata(path, reader_cls)
        assert md["armbridge"] == METADATA["armbridge"] and md["geometry"] == METADATA["geometry"]
        assert md["recording"]["part"] == str(k)
        assert md["recording"]["previous_file"] == ("" if k == 0 else rec.paths[k - 1].name)
        assert read_attachments(path, reader_cls) == ATTACHMENTS
        s = summary(path)
        assert s is not None and s.chunk_indexes and len(s.metadata_indexes) == 3
        total += read_messages(path, reader_cls)
    assert len(total) == 300
    assert sorted(m.sequence for _, c, m in total if c.topic == "/mavlink/rx/arm") == list(range(150))


def test_rotation_by_size(tmp_path):
    """With rotate_bytes set, the recorder moves to a new part once a file reaches that size; no
    message is lost or duplicated across parts and each part is valid with its metadata."""
    rec = make(tmp_path, rotate_bytes=40_000, chunk_bytes=8_000).start()
    for i in range(1000):  # incompressible, so the file size tracks what is written
        rec.write_raw("arm", "rx", os.urandom(50 + i % 150), i)
    rec.close()
    assert len(rec.paths) >= 3, rec.paths
    seen = []
    for path in rec.paths:
        assert path.stat().st_size < 40_000 + 16_000
        assert "armbridge" in read_metadata(path)
        seen += [m.log_time for _, _, m in read_messages(path)]
    assert seen == list(range(1000))


def test_rotation_by_size_smaller_than_the_metadata_makes_no_empty_parts(tmp_path):
    """A rotate_bytes below the size of a part's metadata and attachment still rotates only after a
    message has been recorded in the part: no endless stream of empty parts."""
    rec = make(tmp_path, rotate_bytes=100, chunk_seconds=0.05).start()
    time.sleep(0.3)
    assert len(rec.paths) == 1
    for i in range(3):
        rec.write_raw("arm", "rx", b"\xfd", i)
        assert wait_for(lambda: len(rec.paths) == i + 2)
    time.sleep(0.3)
    rec.close()
    assert len(rec.paths) == 4
    assert [len(read_messages(p)) for p in rec.paths] == [1, 1, 1, 0]


def test_rotation_by_time(tmp_path):
    """With rotate_seconds set, the recorder starts a new part after that long, even with a steady
    trickle of messages; everything written is in exactly one part."""
    rec = make(tmp_path, rotate_seconds=0.3, rotate_bytes=None).start()
    i = 0
    deadline = time.monotonic() + 30
    while len(rec.paths) < 3 and time.monotonic() < deadline:
        rec.write(topics.BRIDGE_TIMING, i, sample_messages()[topics.BRIDGE_TIMING])
        i += 1
        time.sleep(0.005)
    rec.close()
    assert len(rec.paths) >= 3
    times = [m.log_time for p in rec.paths for _, _, m in read_messages(p)]
    assert times == list(range(i))


# ---- queue, close ----------------------------------------------------------------------------------
def test_queue_overflow_is_counted_logged_and_shown(tmp_path, caplog):
    """When the recorder thread cannot keep up and the queue is full, write() returns False; every drop
    is counted in stats.dropped, logged, and what was accepted is all in the file."""
    rec = make(tmp_path, queue_size=10)
    gate = threading.Event()
    real_handle = rec._handle

    def slow_handle(item):
        gate.wait(10)
        real_handle(item)

    rec._handle = slow_handle  # the recorder thread stalls on its first item
    rec.start()
    results = [rec.write(topics.BRIDGE_TIMING, i, sample_messages()[topics.BRIDGE_TIMING]) for i in range(100)]
    assert wait_for(lambda: rec.stats.queue_high_water == 10)
    accepted = [i for i, ok in enumerate(results) if ok]
    assert 10 <= len(accepted) <= 11 and results.count(False) == rec.stats.dropped
    assert rec.stats.queue_high_water == 10
    with caplog.at_level(logging.WARNING, logger="bridge.recorder"):
        gate.set()
        rec.close()
    assert rec.stats.dropped == 100 - len(accepted)
    assert f"dropped {rec.stats.dropped} items" in caplog.text
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == accepted


def test_close_drains_is_idempotent_and_later_writes_are_dropped(tmp_path):
    """close() writes everything still queued, finishes the file with summary and index, can be
    called again harmlessly; write() after close returns False and is counted."""
    rec = make(tmp_path).start()
    for i in range(5000):
        rec.write_raw("arm", "tx", i.to_bytes(4, "little"), i)
    rec.close()
    rec.close()
    assert rec.stats.written == 5000 and rec.stats.current_file is None
    assert rec.write_raw("arm", "tx", b"x", 1) is False
    assert rec.stats.dropped == 1
    s = summary(rec.paths[0])
    assert s.statistics.message_count == 5000 and s.chunk_indexes
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == list(range(5000))
    assert rec.stats.bytes_written == rec.paths[0].stat().st_size


def test_write_before_start_is_dropped_and_counted(tmp_path):
    """Nothing is silently lost before start(): write() returns False and counts the drop."""
    rec = make(tmp_path)
    assert rec.write(topics.BRIDGE_TIMING, 1, {}) is False
    assert rec.stats.dropped == 1
    rec.close()


def test_chunks_reach_the_file_while_recording(tmp_path):
    """While the recorder runs, closed chunks are on disk within about chunk_seconds: a stream reader
    of the still-open file finds the messages written earlier."""
    rec = make(tmp_path, chunk_seconds=0.2).start()
    for i in range(100):
        rec.write_raw("arm", "rx", b"\xfd" + bytes([i]), i)

    def readable() -> int:
        r = TolerantReader(rec.paths[0])
        return sum(1 for _ in r)

    assert wait_for(lambda: readable() == 100)
    assert rec.stats.written == 100 and rec.stats.current_file == rec.paths[0]
    rec.close()


def test_existing_file_is_never_overwritten(tmp_path):
    """A recording whose first part already exists refuses to start with a clear error."""
    make(tmp_path).start().close()
    with pytest.raises(RecorderError, match="exists"):
        make(tmp_path).start()


# ---- failures --------------------------------------------------------------------------------------
class _FullDisk:
    """Replaces the recorder's file write: accepts `budget` bytes (the last write partially), then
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
    """ENOSPC while writing stops the recording: DiskFullError in `error`, on_error called exactly once,
    later writes return False and are counted, and nothing already written is damaged: the file ends
    at a record boundary with every chunk that was written; if space comes back for the summary the
    file is finished and indexed, otherwise `recover` makes it valid."""
    errors = []
    rec = make(tmp_path, chunk_bytes=2000, on_error=errors.append).start()
    monkeypatch.setattr(recorder_mod, "_write_fd", _FullDisk(20_000, transient))
    i = 0
    while rec.error is None and i < 20_000:
        rec.write_raw("arm", "rx", os.urandom(100), i)
        i += 1
        if i % 200 == 0:
            time.sleep(0.01)
    assert wait_for(lambda: rec.error is not None and errors)
    assert isinstance(rec.error, DiskFullError) and "disk full" in str(rec.error)
    assert rec.write_raw("arm", "rx", b"\xfd", 1) is False
    rec.close()
    assert len(errors) == 1 and errors[0] is rec.error
    assert rec.stats.error.startswith("DiskFullError")
    st = rec.stats
    assert st.written + st.dropped == i + 1 and st.written > 0
    tolerant = TolerantReader(rec.paths[0])
    times = [m.log_time for _, _, m in tolerant]
    assert tolerant.error is None  # truncated back to a record boundary: no torn record
    assert times == list(range(st.written))
    if transient:
        assert tolerant.complete and summary(rec.paths[0]).statistics.message_count == st.written
    else:
        assert not tolerant.complete
        report = recover(rec.paths[0], tmp_path / "recovered.mcap")
        assert report.messages_recovered == st.written
        assert summary(tmp_path / "recovered.mcap").statistics.message_count == st.written


def test_free_space_below_minimum_stops_and_finishes_the_file(tmp_path, monkeypatch):
    """When free space drops below min_free_bytes (checked about once a second) recording stops with a
    DiskFullError, on_error is called once, and the file is finished (summary, index) while there is
    still room; start() refuses outright when there is not enough space to begin with."""
    free = {"bytes": 10**12}
    real = os.statvfs

    class _Vfs:
        def __init__(self, st):
            self.f_frsize, self.f_bavail = 1, free["bytes"]

    monkeypatch.setattr(recorder_mod, "_statvfs", lambda p: _Vfs(real(p)))
    errors = []
    cfg = RecorderConfig(out_dir=tmp_path / "logs", prefix="s", min_free_bytes=64 * 2**20)
    rec = Recorder(cfg, METADATA, ATTACHMENTS, on_error=errors.append).start()
    for i in range(100):
        rec.write_raw("arm", "rx", b"\xfd", i)
    assert wait_for(lambda: rec.stats.written == 100)
    free["bytes"] = 10 * 2**20
    assert wait_for(lambda: rec.error is not None)
    rec.close()
    assert isinstance(rec.error, DiskFullError) and "min_free_bytes" in str(rec.error)
    assert len(errors) == 1
    assert summary(rec.paths[0]).statistics.message_count == 100
    with pytest.raises(DiskFullError):
        Recorder(RecorderConfig(out_dir=tmp_path / "logs", prefix="t", min_free_bytes=64 * 2**20), METADATA).start()


def test_unexpected_exception_on_recorder_thread_is_reported(tmp_path, monkeypatch):
    """The recorder thread never dies silently: any exception becomes `error`, is logged, and reaches
    on_error; the file written so far stays readable."""
    errors = []
    rec = make(tmp_path, on_error=errors.append).start()
    rec.write_raw("arm", "rx", b"\xfd", 1)
    assert wait_for(lambda: rec.stats.enqueued == 1 and not rec._queue)

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(recorder_mod._McapFile, "add_message", boom)
    rec.write_raw("arm", "rx", b"\xfd", 2)
    assert wait_for(lambda: errors)
    rec.close()
    assert isinstance(rec.error, RuntimeError) and rec.stats.error == "RuntimeError: boom"
    assert [m.log_time for _, _, m in read_messages(rec.paths[0])] == [1]


def test_real_tmpfs_filling_up(tmp_path):
    """On a real 2 MiB tmpfs the disk fills: the recorder stops with DiskFullError and on_error, and the
    file on the full disk is readable up to the last complete chunk and recoverable elsewhere."""
    with tmpfs(tmp_path / "tiny", "size=2m") as mnt:
        errors = []
        rec = Recorder(RecorderConfig(out_dir=mnt, prefix="full", min_free_bytes=0, chunk_bytes=64_000),
                       METADATA, ATTACHMENTS, on_error=errors.append).start()
        i = 0
        while rec.error is None and i < 100_000:
            rec.write_raw("arm", "rx", os.urandom(200), i)
            i += 1
            if i % 500 == 0:
                time.sleep(0.005)
        assert wait_for(lambda: rec.error is not None)
        rec.close()
        assert isinstance(rec.error, DiskFullError) and len(errors) == 1
        written = rec.stats.written
        assert written > 1000
        tolerant = TolerantReader(rec.paths[0])
        assert [m.log_time for _, _, m in tolerant] == list(range(written))
        report = recover(rec.paths[0], tmp_path / "out.mcap")
        assert report.messages_recovered == written
        assert summary(tmp_path / "out.mcap").statistics.message_count == written
